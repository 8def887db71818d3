# The thesis' motion-parallax setting (section 3.3): whole-pixel eye steps, depth from one pair of frames,
# q read once at the 14th iteration.  Compare with task=parallax (sub-pixel steps, whole sweeps).
defaults:
  - parallax
  - override /coder@_global_.coder: mp   # the thesis' two scales
  - _self_

actions: [-2, -1, 0, 1, 2]
depth:
  pairs: one
  average_from: 14
  refine: none             # the thesis reads q where the eye stopped
  confidence_threshold: 0.15  # the rule of docs/sweep_maps.md for unrefined readings
  map_threshold: null      # maps keep at confidence_threshold
