# Depth inference: `python -m motionparallax.apps.infer checkpoint=PATH frames='DIR/*.png'` prints JSON.
defaults:
  - override hydra/help: infer        # mp-infer --help
  - override hydra/job_logging: none  # no log file, no run directory: a call leaves nothing behind
  - override hydra/hydra_logging: none
  - _self_

checkpoint: ???   # a parallax .pt file or training run directory
frames: ???       # a glob of the K frames of one sweep (sorted by name = order along the sweep)
center: null      # [x, y] of the window in the first frame; null = the object is at the middle frame's centre
device: cpu
hydra:
  run:
    dir: .              # the current directory, which exists: Hydra creates nothing
  output_subdir: null   # no .hydra/ config copies
  job:
    chdir: false
