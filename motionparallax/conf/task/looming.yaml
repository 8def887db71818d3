# Looming: one camera steps forward along its optical axis (task.frames frames task.baseline apart); a
# fronto-parallel object centred on the focus of expansion (the principal point) grows by s* = Z_t/(Z_t − b)
# between frames t and t+1 (Z_t = Z − t·b).  The eye scales frame t+1's window about the focus by s = 1 + q/R:
# q is the px by which that moves a point R = edge_radius px from the focus (the reference window edge), so
# q* = R·b/(Z_t − b): 28.4 px at 1 m, 13.5 px at 2 m for the first pair.  The depth head reads the sweep's q,
# each pair's turned into the first pair's (q₀ = q·R/(R + t·q)).  See docs/looming.md.
# Physical limit (first pair, ∂Z/∂q = (Z − b)²/(R·b)): 3.2 cm per px at 1 m, 14.1 cm per px at 2 m, i.e. an
# edge error of 0.1 px is 0.32 cm at 1 m and 1.41 cm at 2 m, 0.5 px is 1.6 and 7.1 cm (lateral parallax with
# f = 554 px: 1.8 and 7.2 cm per px).  Reached (3 seeds, the stop chosen on validation, 11 unseen photographs,
# docs/looming.md): fixation 0.30/0.29/0.38 px at R, depth MAE 0.45/0.41/0.54 cm at the training depths and
# 0.58/0.96/0.62 cm at random ones.
defaults:
  - parallax
  - _self_

name: looming
motion: forward            # the camera steps along its optical axis (parallax: lateral)
edge_radius: 256           # R, px: q is the scale's motion at R px from the focus of expansion
min_radius: 128            # window centres lie at least this far left or right of the focus (their expansion then
                           # also moves them, a signal the coder reads better than growth about the window's centre;
                           # 3 seeds on photographs: depth MAE 2.3 / 2.8 cm at 128 px, 2.7 / 3.4 cm at 96 px)
object_size: [2.0, 1.5]    # metres; at 2 m it spans 554 × 416 px, room for windows off the focus
builtin_count: 128         # built-in textures to train on (data.builtin_count follows) and the policy reads the square
feature_transform: sqrt    # root of the pooled activity (agent.feature_transform), as task=vergence; 32 and none
                           # before session 15: 3 seeds on unseen photographs, fixation 0.59/0.42/0.92 → 0.28/0.40/0.41
                           # px, depth MAE 1.3/0.5/1.3 → 0.5/0.4/0.4 cm (docs/looming.md)
actions: [-2, -1, -0.5, -0.25, 0, 0.25, 0.5, 1, 2]   # changes of q in px at the reference edge
depth:
  refine: joint            # the reading moved to the minimum of the coder's error next to where the eye stopped, one
                           # scale for the sweep (task.depth.refine; since session 14; 3 seeds on unseen photographs, runs of the Python step:
                           # depth MAE 2.9/2.0/3.2 → 1.4/0.5/1.4 cm at the training depths, docs/looming.md)
  confidence_threshold: 0.15
  map_threshold: null      # maps keep at confidence_threshold
select_after: 30000        # train.select.after: the 30k, 40k, 50k and 60k checkpoints compete on fresh textures (on
                           # those of seed 2 the ends fixate to 0.38/0.35/0.55 px, the chosen 0.38/0.31/0.36; docs/looming.md)
readout: mean              # without exploring the eye makes the policy's expected move (agent.readout; the mode
                           # before session 11: fixation on fresh textures 0.53/0.55/0.79 → 0.33/0.38/0.70 px)
