# Capture sweeps on the rig: `python -m motionparallax.apps.capture out=DIR port=/dev/ttyACM0 camera=0`.
# Thesis section 3.4.1: 4 steps of 3 cm, the object at 40-100 cm moved by hand in 10 cm steps.
defaults:
  - override hydra/help: capture   # python -m motionparallax.apps.capture --help
  - _self_

out: ???                 # the dataset folder (images + manifest.json); an existing one is resumed
port: null               # the XY table: a device path or pyserial URL (socket://host:port, rfc2217://...)
emulate: false           # true: the built-in emulator (firmware compiled for the host) and a virtual camera
camera: 0                # a device index, a video file or an image-sequence pattern
camera_timeout: 5.0      # seconds a frame may take; a camera that stops delivering ends the capture (exit 2)
width: null              # requested resolution and exposure (what the camera reports is recorded)
height: null
exposure: null
depths: [0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]   # object depths in metres, in capture order
lateral_step_mm: 30.0    # camera step between frames
steps: 4                 # steps per sweep (frames = steps + 1)
start_mm: 10.0           # table position of the first frame (after homing)
interactive: true        # ask to confirm each depth; interactive=false for automation
timeout: 2.0             # serial timeout per reply (moves get their travel time on top)
seed: 0                  # the virtual camera's textures
emulator:                # emulate=true: inject a fault to rehearse failures (see motionparallax.sources.rig.FAULTS)
  fault: null
  fault_after: 1         # ... on the reply to this command
virtual:                 # the virtual camera (emulate=true): the shift source's exact projection
  camera: {width: 640, height: 480, hfov_deg: 60, focal_px: null}
  object_size: [0.6, 0.45]
  background_depth: 2.5
hydra:
  run:
    dir: outputs/capture/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
