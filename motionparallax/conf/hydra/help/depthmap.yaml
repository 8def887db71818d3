# `mp-depthmap --help` (Hydra's help, per app; `--hydra-help` is Hydra's own).
app_name: mp-depthmap
header: "mp-depthmap: a dense disparity map of a stereo pair (vergence checkpoint) or depth map of a sweep (parallax)"
footer: |-
  Every setting and its default: mp-depthmap --cfg job    Hydra's flags: mp-depthmap --hydra-help
template: |-
  ${hydra.help.header}

  Stereo: every `step` px of the left image gets a disparity from the coder's patch costs over the range
  (method=patch) or from a scan and the greedy policy (method=vergence).  Writes disparity.npy and
  confidence.npy (H × W float32, NaN: no estimate or rejected), their PNGs (colour bar, NaN in grey) and
  summary.json; with gt=FILE also coverage, bad-1.0, bad-2.0 and the average error.
  Sweep: the trained eye fixates every `step` px of the first frame through the K frames at once; writes
  depth.npy, confidence.npy, their PNGs and summary.json; with gt=DEPTHS.npy also coverage, MAE and the
  fraction of errors over 10 cm.

  Usage: mp-depthmap checkpoint=PATH left=L right=R out=DIR [gt=FILE] [step=8] [disparity_range=[0,64]]
         mp-depthmap checkpoint=PATH frames='sweep/*.png' out=DIR [gt=DEPTHS.npy] [step=16]

  Options
    checkpoint=PATH          a .pt file or training run directory (vergence or parallax); required
    left=FILE right=FILE     the rectified pair, same size; or
    frames=GLOB              a lateral sweep's K frames (quoted glob, sweep order by name)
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
