# A dataset captured on the rig (`python -m motionparallax.apps.capture out=DIR ...`): training and evaluation
# run on its recorded sweeps, the thesis' way (section 3.4.1).  The task must match it: task=parallax_rig
# (4 × 3 cm, 40-100 cm), task.camera = the camera's intrinsics, task.object_size = where the object is.
source: recorded
path: ???                # the dataset folder (manifest.json + frames)
