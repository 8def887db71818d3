# Online training on the rig (thesis section 3.4, live): the XY table moves the camera while the agent learns.
# At each new depth of the schedule the object is placed (you are asked; the emulator's virtual camera is
# told), the table homes, steps the camera task.frames × task.baseline sideways and a frame is grabbed at each
# stop; the sweep is kept while the schedule stays at that depth.  The task must match the rig:
# task=parallax_rig, task.camera = the camera's intrinsics, task.object_size = the object's front.
source: serial
url: null                # the XY table: a device path (/dev/ttyACM0) or pyserial URL (socket://host:port, rfc2217://...)
baudrate: 115200         # the sketch's
timeout: 2.0             # seconds any reply may take (moves get their travel time on top)
retries: 2               # extra tries of a command that is safe to repeat (queries, HOME, MOVE)
camera: 0                # a device index, a video file or an image-sequence pattern (as capture's)
camera_timeout: 5.0      # seconds a frame may take; a camera that stops delivering ends the run (exit 2)
width: null              # requested resolution and exposure; the frames must be task.camera's size
height: null
exposure: null
start_mm: 10.0           # table position of a sweep's first frame (after homing)
home: sweep              # sweep: home before every sweep (as capture); start: once, before the first
settle_s: 0.0            # seconds to wait after each move before grabbing
discard_frames: 0        # frames read and dropped after each move (a webcam buffers frames from before it)
interactive: true        # ask before each new depth; false for automation (emulate=true never asks)
emulate: false           # true: the firmware compiled for the host on a local TCP port, and a virtual camera on it
emulator:                # emulate=true
  fault: null            # rehearse a failure: no_reply, garbage, partial, disconnect, limit (motionparallax.sources.rig.FAULTS)
  fault_after: 1         # ... on the reply to this command (ID?, CFG? are the first two)
  limit_mm: 50.0         # fault=limit: where something blocks the axis
  time_scale: 0.0        # real seconds per simulated second of motion (0: moves complete at once, 1: real speed)
  textures_seed: 1       # the virtual scene's built-in textures (the first on the object, the second behind)
