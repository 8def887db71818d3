# The base steps sideways by value metres instead of the task's baseline (another robot, another gait):
# invalidates motion parallax; stereo and looming stay valid.
name: lateral_step
value: 0.07
