# The coder of the default (sub-pixel) tasks, vergence and parallax: the thesis' coarse and fine scales plus a
# finest one at full resolution.
# At 2× reduction the fine scale sees a 1.5 px fixation error as 0.75 px, too little to pull the eye back;
# the full-resolution scale makes it visible (task=parallax, 3 seeds: fixation AME 0.49/0.78/1.02 px and
# depth MAE 0.7/0.6/0.8 cm against 0.47/0.93/1.64 px and 1.25/1.41/1.23 cm with two scales; task=vergence,
# 420 photograph trials, 3 seeds: AME 0.39/0.88/0.72 px against 0.65/1.20/0.84 px, docs/depthmaps.md).
defaults:
  - mp
  - _self_

scales:
  finest: {window: 40, downsample: 1, stride: 4}   # 81 patches of 8x8 from the central 40 px
