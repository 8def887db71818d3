# `mp-depthmap --help` (Hydra's help, per app; `--hydra-help` is Hydra's own).
app_name: mp-depthmap
header: "mp-depthmap: a dense disparity map of a rectified stereo pair, from a trained vergence checkpoint"
footer: |-
  Every setting and its default: mp-depthmap --cfg job    Hydra's flags: mp-depthmap --hydra-help
template: |-
  ${hydra.help.header}

  The eyes fixate a grid of points (every `step` px): a scan of the coder's reconstruction error over the
  disparity range starts each eye, the greedy policy converges from there.  Writes disparity.npy and
  confidence.npy (H × W float32, NaN: no estimate or rejected), disparity.png and confidence.png (with a
  colour bar, NaN in grey) and summary.json; with gt=FILE also prints coverage, bad-1.0, bad-2.0 and the
  average error over the pixels with ground truth.

  Usage: mp-depthmap checkpoint=PATH left=L right=R out=DIR [gt=FILE] [step=8] [disparity_range=[0,64]]

  Options
    checkpoint=PATH          a vergence .pt file or training run directory; required
    left=FILE right=FILE     the rectified pair, same size; required
    out=DIR                  where the maps go (created); required
    gt=FILE                  ground-truth disparity: .npy, .pfm or PNG (16-bit: value/256; 0 or inf = unknown)
    step=8                   px between grid points
    disparity_range=[0,64]   the range of d = x_left − x_right to scan (px)
    method=patch             patch: the coder's 16 px patch cost volume, semi-global, left-right check;
                             vergence: a coarse scan, then the greedy policy converges
    steps=6                  method=vergence: greedy policy actions after the scan
    threshold=T              reject estimates of confidence < T (null: the default; 0: keep all)
    threads=0 device=cpu progress=true

  Example
    mp-depthmap checkpoint=outputs/2026-01-01/12-00-00 left=im0.png right=im1.png out=outputs/map gt=disp0.pfm

  ${hydra.help.footer}
