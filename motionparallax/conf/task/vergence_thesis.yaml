# Binocular vergence in the thesis' setting (chapter 2): whole-pixel actions and whole-pixel input disparities.
# task=vergence (the default) is the sub-pixel setting.  The name stays `vergence`: code and checkpoints
# tell the tasks apart by it, and both are the same env.
name: vergence
actions: [-2, -1, 0, 1, 2]  # vergence changes in px (thesis)
combine: concat     # pooled activity of the scales: concat (2N features) or sum (eq. 2.14, N features)
stimulus_period: 10 # actions per stimulus (image, window, disparity)
train_steps: 40000  # default train.steps for this task
num_envs: 4         # default train.num_envs: 4 eyes average each update (B = 1 is the thesis' single eye)
builtin_size: 320   # side of the built-in images (px): 128 px windows at random places
integer_disparity: true  # whole-pixel input disparities (data.integer_disparity follows it)
subpixel_phase: false  # both windows of a stimulus moved by one random sub-pixel phase, so that the interpolation's
                    # blur does not depend on the eye state (envs/vergence.py, docs/vergence.md)
ame_iteration: 9    # AME (eq. 2.16) is read after this many actions of a stimulus
