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


def run_app(fn: Callable[..., T], *args) -> T:
    """``fn(*args)``, with bad input or a numerical fault printed as ``error: ...`` instead of a traceback."""
    try:
        return fn(*args)
    except NumericalFault as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)
    except BAD_INPUT as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
