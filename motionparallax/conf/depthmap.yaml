# Stereo disparity map: `python -m motionparallax.apps.depthmap checkpoint=PATH left=L right=R out=DIR`.
defaults:
  - override hydra/help: depthmap      # mp-depthmap --help
  - override hydra/job_logging: none   # no log file, no run directory: the app writes only to `out`
  - override hydra/hydra_logging: none
  - _self_

checkpoint: ???        # a vergence .pt file or training run directory
left: ???              # the rectified pair's left image (any format OpenCV reads; grey or colour)
right: ???             # and its right image, of the same size
out: ???               # folder for disparity.npy, confidence.npy, disparity.png, confidence.png, summary.json
gt: null               # optional ground-truth disparity (.npy, .pfm, or a PNG: 16-bit /256 or 8-bit; 0/inf = unknown)
method: patch          # patch: the coder's 16 px patch cost volume, semi-global, left-right check; vergence: scan + policy
step: 8                # px between grid points (map cells)
disparity_range: [0, 64]   # [min, max] px of d = x_left − x_right that the scan covers
steps: 6               # method=vergence: greedy policy actions after the scan
threshold: null        # estimates of lower confidence become NaN; null: the default (docs/depthmaps.md), 0: keep all
batch: 512             # eyes per coding call (memory: ~70 MB per 512)
threads: 0             # torch threads; 0: all cores
device: cpu
progress: true         # a progress bar over the batches
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
