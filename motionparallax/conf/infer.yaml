# Depth inference: `python -m motionparallax.apps.infer checkpoint=PATH frames='DIR/*.png'` prints JSON.
checkpoint: ???   # a parallax .pt file or training run directory
frames: ???       # a glob of the K frames of one sweep (sorted by name = order along the sweep)
center: null      # [x, y] of the window in the first frame; null = the object is at the middle frame's centre
device: cpu
hydra:
  run:
    dir: outputs/infer/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
