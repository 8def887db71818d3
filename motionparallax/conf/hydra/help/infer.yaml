# `mp-infer --help` (Hydra's help, per app; `--hydra-help` is Hydra's own).
app_name: mp-infer
header: "mp-infer: the depth of the object in one sweep of frames, from a trained parallax checkpoint"
footer: |-
  Every setting and its default: mp-infer --cfg job    Hydra's flags: mp-infer --hydra-help
template: |-
  ${hydra.help.header}

  The eye fixates the object through the K frames of one sideways sweep and the depth head reads the depth
  from how far it turned.  Prints JSON (depth_m, shift_px, the shift of every pair, the frames); writes nothing.

  Usage: mp-infer checkpoint=PATH frames='GLOB' [center=[X,Y]]

  Options
    checkpoint=PATH          a parallax .pt file or training run directory; required
    frames='DIR/*.png'       the K frames of one sweep, sorted by name = order along it (quote the glob); required
    center=[X,Y]             the window's centre in the first frame (null: the middle frame's centre)
    device=cpu|cuda

  The camera and the sweep must be the ones the checkpoint was trained with (task.camera, task.baseline).

  Example
    mp-infer checkpoint=outputs/2026-01-01/12-00-00 frames='sweep_0.80/*.png'

  ${hydra.help.footer}
