# Depth maps: `mp-depthmap checkpoint=PATH left=L right=R out=DIR` (a stereo pair, vergence checkpoint) or
# `mp-depthmap checkpoint=PATH frames=GLOB out=DIR` (a lateral sweep, parallax checkpoint).
defaults:
  - override hydra/help: depthmap      # mp-depthmap --help
  - override hydra/job_logging: none   # no log file, no run directory: the app writes only to `out`
  - override hydra/hydra_logging: none
  - _self_

checkpoint: ???        # a .pt file or training run directory: vergence (left/right) or parallax (frames)
left: null             # the rectified pair's left image (any format OpenCV reads; grey or colour)
right: null            # and its right image, of the same size
frames: null           # or a parallax sweep: a quoted glob of its K frames, in sweep order by name
out: ???               # folder for disparity.npy (or depth.npy), confidence.npy, their PNGs, summary.json
gt: null               # optional ground truth: disparity (.npy, .pfm, PNG: 16-bit /256; 0/inf = unknown), or
                       # for a sweep a .npy of depths in metres
method: patch          # patch: the coder's 16 px patch cost volume, semi-global, left-right check; vergence: scan + policy
step: null             # px between grid points (map cells); null: 8 for a pair, 16 for a sweep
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
