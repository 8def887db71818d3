# The right eye blurred by a Gaussian of sigma = value px: the stereo fixation must adapt (coder and policy).
name: blur
value: 2.0
