# `mp-evaluate --help` (Hydra's help, per app; `--hydra-help` is Hydra's own).
app_name: mp-evaluate
header: "mp-evaluate: how well a trained checkpoint fixates (and, for parallax, reads depth) on fresh stimuli"
footer: |-
  Every setting and its default: mp-evaluate --cfg job    Hydra's flags: mp-evaluate --hydra-help
template: |-
  ${hydra.help.header}

  Runs the learned policy greedily, with no learning, and writes metrics.json and the figures to the run
  directory (outputs/evaluate/DATE/TIME, or hydra.run.dir=DIR); prints the metrics. A task=integrated run is
  evaluated on the cue-conflict set made from data.images=DIR (or data.builtin_seed=1): integrated.*.
  Vergence: the AME over `trials` stimuli (eq. 2.16), the error per disparity, ame_curve.png (fig. 2.11) and
  tracking.png (figs. 2.13/2.14).  Parallax: the fixation AME and the depth tables 3.1/3.2, the histogram (fig. 3.9).

  Usage: mp-evaluate checkpoint=PATH [KEY=VALUE ...]

  Main options
    checkpoint=PATH          a .pt file or a training run directory (its checkpoints/best.pt if it chose its
                             stop on validation, train.select, else checkpoints/last.pt); required
    trials=100               vergence: stimuli, run in one batch
    seed=12345               draws the trials' images, windows and depths
    data.images=DIR          a folder of images the agent never saw (null: as in training)
    data.builtin_seed=N      or a fresh built-in set (training's is 20150101)
    data.builtin_count=N     ... of N textures (default: as many as training's)
    parallax.sweeps_per_depth=10   parallax: fresh sweeps per depth
    task=vergence|parallax|looming   optional: checked against the checkpoint's task
    threads=1 device=cpu

  Examples
    mp-evaluate checkpoint=outputs/2026-01-01/12-00-00
    mp-evaluate checkpoint=run/checkpoints/last.pt data.builtin_seed=1 trials=420

  ${hydra.help.footer}
