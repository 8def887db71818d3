"""From the eye's movement to depth: sweep readout, the depth head, its calibration and the inference classes."""
