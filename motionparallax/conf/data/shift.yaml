# Shift source: the right eye sees the image shifted by the input disparity (thesis section 2.2).
source: shift
images: null            # folder of PNG/JPEG/TIFF images; null = the built-in procedural set
builtin_count: 32       # images in the built-in set
builtin_seed: 20150101  # the built-in set's own seed (another value: a fresh set of the same kind, e.g. to test on)
builtin_size: ${task.builtin_size}  # their side in px: the task's choice (vergence 320, parallax 640)
max_disparity: 10       # input disparities in [-max, max] px
integer_disparity: ${oc.select:task.integer_disparity,true}  # whole-pixel disparities (the thesis); false = continuous;
                        # the default: the task's choice (task=vergence false, task=vergence_thesis true)
max_vergence: 16        # the vergence is clipped to [-max, max] px
random_center: true     # windows at random positions (false: the image centre, as the thesis)
