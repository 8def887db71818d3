#!/usr/bin/env python
"""Reproduce the thesis' figures and tables, side by side with the thesis' numbers.

    python scripts/reproduce.py                 # seeds 0 1 2, every part, as many jobs as cores (< 2 h on 2 cores)
    python scripts/reproduce.py --quick         # every section in a few minutes: a smoke test of the pipeline
    python scripts/reproduce.py --dry-run       # the plan and the time estimate
    python scripts/reproduce.py --parts vergence parallax --seeds 0 1 2 3 --jobs 2 --out outputs/my_report

Writes ``report.md``, ``report.json`` and ``figures/`` under ``outputs/reproduce/<time>/`` (see
:mod:`motionparallax.apps.reproduce`).  Exit status 1 if a section is missing or has a number that is not finite.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the checkout's package, without installing

from motionparallax.apps.reproduce import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
