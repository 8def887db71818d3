"""What every app does with an error the user can fix: one line on stderr and a distinct exit code."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from motionparallax.runtime.checkpoint import CheckpointError
from motionparallax.runtime.guard import NumericalFault
from motionparallax.runtime.resources import ResourceError
from motionparallax.runtime.rundir import RunDirError
from motionparallax.runtime.schema import ConfigError
from motionparallax.runtime.signals import install_exit_signals, interrupt_exit
from motionparallax.sources.images import ImageError
from motionparallax.sources.rig.xytable import RigError

T = TypeVar("T")
CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")  # the Hydra configs, shipped in the package
BAD_INPUT = (ConfigError, ImageError, CheckpointError, RigError, RunDirError, ResourceError)  # exit 2
# a run that went numerically wrong: exit 3; SIGINT / SIGTERM outside the training loop: 130 / 143


def run_app(fn: Callable[..., T], *args, raise_faults: bool = False) -> T:
    """``fn(*args)``, with bad input or a numerical fault printed as ``error: ...`` instead of a traceback.

    ``raise_faults``: after printing, re-raise a numerical fault instead of exiting, so that a sweep's
    launcher records that one job as failed and runs the others.  SIGINT / SIGTERM: one line, exit 130 / 143."""
    install_exit_signals()
    try:
        return fn(*args)
    except KeyboardInterrupt as e:
        interrupt_exit(e)
    except NumericalFault as e:
        print(f"error: {e}", file=sys.stderr)
        if raise_faults:  # the message is the report: no traceback through the training loop
            raise type(e)(*e.args) from None
        sys.exit(3)
    except BAD_INPUT as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
