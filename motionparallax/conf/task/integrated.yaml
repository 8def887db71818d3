# Cue integration (thesis, open question 4.3.2): a binocular head on a base that steps sideways and forward.
# Composes cues trained on their own tasks (one run each) and calibrates the stereo depth head, the parallax head's
# 1/Z = a·q + b (on the cue's depth data) and the fusion with its depth prior (on scenes of the cues' training
# images; motionparallax/apps/integrate.py); mp-evaluate runs the cue-conflict set.
name: integrated
cues:                 # trained runs (a run directory or a .pt); null leaves a cue out (at least two)
  stereo: null        # a task=vergence run
  parallax: null      # a task=parallax run: its camera, frames and lateral step are the head's
  looming: null       # a task=looming run: its forward step is the head's
eye_baseline: 0.065   # metres between the eyes
depth_min: 1.0        # the depths calibrated for (and the stereo eye starts at the middle disparity of)
depth_max: 2.0
looming_window: [128, 80]  # the looming cue's window centre, px right of and below the focus of expansion: off
                      # its row and column, so it sees the expansion along x and y (at [128, 96], horizontal
                      # structure: 39 → 4.5 cm on 12 scenes, ordinary photos 1.1 → 1.5 cm, against the task's
                      # default [128, 0]); null: default.
                      # 80, not 96 (session 14): at 1.0 m the sweep carries the window to 1.43× its offset, and 96 px
                      # crossed the 136 px within which the scaled windows fit the frame (docs/integration.md)
stereo_steps: 10      # greedy vergence steps per fixation (the estimate: the mean of the last 4)
stereo_hidden: 10     # sigmoid units of the stereo depth head (as the parallax one, fig. 3.6)
combine: concat       # (unused by the composition: each cue keeps its own)
calibration:
  source: shift       # the calibration scenes rendered by exact projection (shift) or in the PyBullet scene (pybullet)
  per_class: 40       # fusion: calibration scenes per class, from the cues' training images
  builtin_seed: null  # fusion: null draws those scenes from the cues' training images; a seed, from a fresh built-in
                      # set of 32 (task.builtin_size px) that none of the cues trained on, so that each cue's
                      # predicted variance is of textures it has not seen (the stereo head keeps the training images)
  stereo_per_depth: 10  # stereo depth head: pairs of ordinary boards per depth 1.0, 1.1, ..., 2.0 m (as chapter 3)
  classes: [photo, horizontal, bars, low_contrast, small]   # see motionparallax/sources/cue_conflict.py
  depth_prior: true   # fusion: the calibration depths' mean and variance as a Gaussian prior (the posterior mean):
                      # where every cue rejects its reading it pulls the blend toward the middle of the range
  sweep_heads:        # a sweep cue's depth head: own (the cue run's network) or inverse (1/Z = a·q + b, least
    parallax: inverse # squares on the cue's depth data: the network can bend between its training depths)
    looming: own
train_steps: 0        # nothing is trained by gradient: the cues come trained
num_envs: 1
builtin_size: 640
