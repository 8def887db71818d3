"""The real rig of thesis section 3.4: a camera on a serial-driven XY table (firmware, driver, emulator)."""

from motionparallax.sources.rig.emulator import FAULTS, RigEmulator, build_host_firmware
from motionparallax.sources.rig.xytable import RigError, XYTable

__all__ = ["FAULTS", "RigEmulator", "RigError", "XYTable", "build_host_firmware"]
