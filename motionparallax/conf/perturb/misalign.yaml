# The right eye's image value px lower than the left's (vertical misalignment): the stereo fixation must adapt.
name: misalign
value: 1.0
