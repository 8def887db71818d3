"""Where images come from: image sets, the exact-projection shift source, the PyBullet scene and the rig."""
