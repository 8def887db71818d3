# The lens' focal length times value: invalidates stereo and motion parallax (disparity and shift scale with f);
# looming stays valid (the scale change between frames does not depend on f).
name: focal
value: 0.8
