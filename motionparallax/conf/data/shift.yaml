# Shift source: the right eye sees the image shifted by the input disparity (thesis section 2.2).
source: shift
images: null            # folder of PNG/JPEG/TIFF images; null = the built-in procedural set
builtin_count: ${oc.select:task.builtin_count,32}  # images in the built-in set: the task's choice (vergence, looming 128), else 32
builtin_seed: 20150101  # the built-in set's own seed (another value: a fresh set of the same kind, e.g. to test on)
builtin_size: ${task.builtin_size}  # their side in px: the task's choice (vergence 320, parallax 640)
max_disparity: 10       # input disparities in [-max, max] px
integer_disparity: ${oc.select:task.integer_disparity,true}  # whole-pixel disparities (the thesis); false = continuous;
                        # the default: the task's choice (task=vergence false, task=vergence_thesis true)
max_vergence: 16        # the vergence is clipped to [-max, max] px
random_center: true     # windows at random positions (false: the image centre, as the thesis)
objects: null           # several boards before the background instead of the task's one object, e.g.
                        # [{size: [0.5, 0.6], x: 0.2, y: 0.0, depth: 1.2, texture: null}, ...]: size (w, h) m, centre x m right
                        # of the sweep's middle and y m above the eye, depth m (null: the sweep's depth), texture: image index
                        # (null: random). Used by the evaluation (multi-object sweeps, depth maps), not by training
