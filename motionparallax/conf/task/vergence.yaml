# Binocular vergence (thesis chapter 2): left|right windows of one shifted image, with sub-pixel vergence
# steps (the right window is cropped at a fractional x by linear interpolation) and continuous input
# disparities, and a third, full-resolution coder scale (coder=mp_finest: sub-pixel errors stay visible to it).
# task=vergence_thesis is the thesis' whole-pixel, two-scale setting.
defaults:
  - override /coder@_global_.coder: mp_finest
  - _self_

name: vergence
actions: [-2, -1, -0.5, -0.25, 0, 0.25, 0.5, 1, 2]  # vergence changes in px (thesis: [-2, -1, 0, 1, 2])
combine: concat     # pooled activity of the scales: concat (2N features) or sum (eq. 2.14, N features)
stimulus_period: 10 # actions per stimulus (image, window, disparity)
train_steps: 40000  # default train.steps for this task
num_envs: 4         # default train.num_envs: 4 eyes average each update (B = 1 is the thesis' single eye)
builtin_size: 320   # side of the built-in images (px): 128 px windows at random places
builtin_count: 128  # built-in images to train on (32 before session 10: the policy generalised worse to photographs,
                    # docs/depthmaps.md)
feature_transform: sqrt  # the policy reads the square root of the pooled activity (agent.feature_transform;
                    # none before session 10, docs/depthmaps.md)
integer_disparity: false  # continuous input disparities in ±data.max_disparity (data.integer_disparity follows it)
subpixel_phase: false  # both windows of a stimulus moved by one random sub-pixel phase, so that the interpolation's
                    # blur does not depend on the eye state (envs/vergence.py, docs/vergence.md)
ame_iteration: 9    # AME (eq. 2.16) is read after this many actions of a stimulus
readout: mean       # without exploring the eye makes the policy's expected move (agent.readout; the most probable
                    # action before session 11, which oscillates ±0.5 px about fixation, docs/depthmaps.md)
