# The eyes value metres apart instead of task.eye_baseline (the head grows): invalidates stereo.
name: eye_baseline
value: 0.08
