# `python -m motionparallax.apps.capture --help` (Hydra's help, per app; `--hydra-help` is Hydra's own).
app_name: capture
header: "capture: record sweeps on the rig (the XY table moves the camera) as a dataset to train and evaluate on"
footer: |-
  Every setting and its default: python -m motionparallax.apps.capture --cfg job
template: |-
  ${hydra.help.header}

  For each object depth (you move the object and confirm, or interactive=false): home the table, step the
  camera sideways, grab a frame at each stop.  Frames and manifest.json are written atomically as they come:
  run it again with the same out=DIR and it goes on from the first missing frame.
  Train on the result with: mp-train task=parallax_rig data=recorded data.path=DIR

  Usage: python -m motionparallax.apps.capture out=DIR (port=URL camera=N | emulate=true) [KEY=VALUE ...]

  Main options
    out=DIR                  the dataset folder; required (an existing one is resumed)
    port=/dev/ttyACM0        the XY table: a device path or a pyserial URL (socket://host:port, rfc2217://...)
    camera=0                 a device index, a video file or an image-sequence pattern
    emulate=true             the built-in emulator and a virtual camera instead of the rig
    depths=[0.4,0.5,...]     object depths in metres, in capture order
    lateral_step_mm=30 steps=4 start_mm=10    the sweep (thesis section 3.4.1: 4 steps of 3 cm)
    interactive=false        no questions, for automation

  Examples
    python -m motionparallax.apps.capture out=data/rig port=/dev/ttyACM0 camera=0
    python -m motionparallax.apps.capture out=/tmp/rig emulate=true interactive=false

  ${hydra.help.footer}
