"""What every app relies on: config factories and validation, checkpoints, resume, numerical guards, CLI errors."""
