# Evaluation app: `python -m motionparallax.apps.evaluate checkpoint=PATH [data.images=DIR]`.
defaults:
  - coder: null        # (only so that a task's choice of coder composes; the checkpoint's coder is used)
  - task: null         # optional task=vergence|parallax|looming: checked against the checkpoint's task
  - override hydra/help: evaluate   # mp-evaluate --help
  - _self_

checkpoint: ???        # a .pt file or a training run directory (its checkpoints/best.pt, else last.pt)
trials: 100            # stimuli, run greedily in one batch, no learning (eq. 2.16)
seed: 12345            # draws the images and window positions of the trials
device: cpu
threads: 1
readout: null          # how the eye acts: mode (the most probable action) | mean (the expected move); null = the
                       # checkpoint's agent.readout
data:                  # null = as in the checkpoint's training config
  images: null         # a folder of images the agent never saw
  builtin_seed: null   # or a fresh built-in set: a seed other than training's (20150101)
  builtin_count: null  # how many built-in textures (null = training's): compare runs trained on different counts
  random_center: null
  max_disparity: null
  url: null            # data=serial checkpoints: the rig's port (null: training's), the camera,
  camera: null         # and interactive=false for an unattended evaluation
  interactive: null
  objects: null        # task=parallax: several boards before the wall (see conf/data/shift.yaml); null = training's
parallax:              # task=parallax checkpoints: fresh sweeps of the (test) images, greedy
  sweeps_per_depth: 10 # sweeps (new scene each) per depth
  random_depths: [1.25, 1.53, 1.77, 1.92]  # table 3.2's depths ...
  random_uniform: 16   # ... plus this many uniform in [depth_min, depth_max], drawn from `seed`
  map_scenes: 2        # with data.objects: depth maps of this many multi-object sweeps (new textures each) ...
  map_step: 16         # ... fixating every map_step-th px of the first frame
  confidence_threshold: null  # keep estimates of at least this confidence; null = the checkpoint's task.depth one
  map_threshold: null  # with data.objects: keep map points of at least this confidence; null = the checkpoint's
integrated:            # task=integrated runs: the cue-conflict set (motionparallax/sources/cue_conflict.py) of data.images
  source: shift        # render them by exact projection (shift) or in the PyBullet scene (pybullet)
  per_class: 80        # scenes per class (20 before session 17: too few to tell a cell 10 % over, docs/integration.md)
  classes: [photo, horizontal, bars, low_contrast, small, near, far]
tracking:              # vergence, fig. 2.13/2.14: input disparity steps, vergence follows
  steps_per_disparity: 20
  settle_after: 10     # the settled error counts the steps from this one on within each disparity
  disparities: [0, 6, -4, 9, -8, 2, -10, 5, 0]
hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
