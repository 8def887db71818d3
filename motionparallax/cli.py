"""What every app does with an error the user can fix: one line on stderr and a distinct exit code."""

from __future__ import annotations

import sys
from typing import Callable, TypeVar

from .checkpoint import CheckpointError
from .guard import NumericalFault
from .images import ImageError
from .rig.xytable import RigError
from .schema import ConfigError

T = TypeVar("T")
BAD_INPUT = (ConfigError, ImageError, CheckpointError, RigError)  # exit 2
# a run that went numerically wrong: exit 3


def run_app(fn: Callable[..., T], *args, raise_faults: bool = False) -> T:
    """``fn(*args)``, with bad input or a numerical fault printed as ``error: ...`` instead of a traceback.

    ``raise_faults``: after printing, re-raise a numerical fault instead of exiting, so that a sweep's
    launcher records that one job as failed and runs the others."""
    try:
        return fn(*args)
    except NumericalFault as e:
        print(f"error: {e}", file=sys.stderr)
        if raise_faults:  # the message is the report: no traceback through the training loop
            raise type(e)(*e.args) from None
        sys.exit(3)
    except BAD_INPUT as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
