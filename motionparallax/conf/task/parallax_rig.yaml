# The thesis' real experiment (section 3.4): 4 steps of 3 cm, the object at 40-100 cm in 10 cm steps.
defaults:
  - parallax
  - _self_

baseline: 0.03
frames: 5
depth_min: 0.4
depth_max: 1.0
depth_step: 0.1
object_size: [0.6, 0.45]
background_depth: 2.5
