# Motion parallax (thesis chapter 3): one camera sweeps sideways, the eye keeps the object fixated across
# successive frames, and the depth head reads the depth from how far the eye turned.  This is the
# beyond-the-thesis setting (sub-pixel eye steps, every pair of a sweep, a third, full-resolution coder scale);
# task=parallax_thesis is the thesis'.
defaults:
  - override /coder@_global_.coder: mp_finest
  - _self_

name: parallax
combine: concat            # pooled activity of the scales: concat (2N features) or sum (eq. 2.14)
actions: [-2, -1, -0.5, -0.25, 0, 0.25, 0.5, 1, 2]   # eye-rotation changes in px (sub-pixel: interpolated)
camera: {width: 640, height: 480, hfov_deg: 60, focal_px: null}   # focal_px null: from hfov → f = 554.3 px
frames: 5                  # K frames per sweep
baseline: 0.10             # b: metres between successive frames
object_size: [1.0, 0.75]   # the textured object plane (w, h) in metres, centred on the sweep
background_depth: 4.0      # the textured background plane, metres
depth_min: 1.0             # training depths depth_min, +depth_step, ..., depth_max, then back to depth_min
depth_max: 2.0
depth_step: 0.1
pairs_per_depth: 5         # random pairs of successive frames per depth (thesis: 5)
pair_period: 15            # actions per pair (thesis: 15)
ame_iteration: 14          # (q, d) recorded and the AME read after this many actions of a pair (thesis: 14)
start_shift: null          # q at the start of a greedy sweep (calibration, evaluation, inference), px; null = middle of
                           # f·b/d over the depth range; also of each training pair when start_at_random_depth is false
start_at_random_depth: true   # training pairs start at f·b/d′ of a random training depth d′: the starting error q − q* is
                             # symmetric about 0 (false: at start_shift, +2.8 px on average, which the coder learns as a bias)
start_jitter: 6.0          # ± uniform px added to each training pair's start (larger corrections generalise better)
max_shift: null            # q is clipped to [0, max_shift]; null = f·b/depth_min + 8
train_steps: 60000         # default train.steps for this task
num_envs: 1                # default train.num_envs (the thesis' single eye)
builtin_size: 640          # built-in textures (px): ~1:1 on the object at 1.15 m, so they stay sharp when near
depth:
  pairs: all               # all: track through the whole sweep, average q over its K−1 pairs; one: first pair only (thesis)
  average_from: 10         # q averaged over actions average_from..ame_iteration of a pair (= ame_iteration: one reading, thesis)
  refine: joint            # the head reads q at the minimum of the coder's error next to where the eye stopped, the pairs
                           # together (pair: each on its own; none: where the eye stopped, as before session 12); chosen
                           # on validation photographs (docs/sweep_maps.md); depth maps read where the eye stopped
  hidden: 10               # sigmoid units of the depth head (fig. 3.6)
  calibration_sweeps: 20   # greedy sweeps per training depth that make the depth data D (eq. 3.1)
  max_epochs: 1000         # Levenberg–Marquardt epochs at most
  max_fail: 6              # early stop after this many epochs without a better validation error
  confidence_threshold: 0.10  # an estimate is kept when its confidence reaches this (depth/sweep_confidence.py); chosen
                              # on validation photographs that neither training nor the test set uses, shift and scene
                              # (kept MAE ≤ 1.5 cm, none > 10 cm; docs/sweep_maps.md); 0.15 for unrefined readings
  map_threshold: 0.20      # a depth map's points (their windows may mix depths): chosen on validation maps of two
                           # boards (kept points off by > 10 cm ≤ 2 %); null: confidence_threshold
