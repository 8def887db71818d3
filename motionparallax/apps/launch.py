"""The apps' entry points: ``mp-train = "motionparallax.apps.launch:train"`` and so on, and ``python -m``.

Importing :mod:`motionparallax` changes no process-wide setting; an app that wants one makes it here, in its
entry point, before torch is imported (``GOMP_SPINCOUNT`` is read when torch loads libgomp).  Each entry
point then checks the command line's overrides against its config's settings — a typo'd ``key=value`` or a
``+key=value`` that no setting has is one line on stderr and exit 2 before Hydra starts — and runs the app.
Hydra's own flags (``--help``, ``--cfg job``, ``-m`` ...) pass through unchanged.  SIGINT / SIGTERM at any
moment, the imports and Hydra's start-up included, end with one line and exit 130 / 143
(:func:`motionparallax.runtime.signals.exit_on_signals`).
"""

from __future__ import annotations

import importlib
import os
import sys

PROGS = {
    "config": "mp-train",
    "evaluate": "mp-evaluate",
    "infer": "mp-infer",
    "depthmap": "mp-depthmap",
    "capture": "python -m motionparallax.apps.capture",
}
MODULES = {
    "config": "motionparallax.apps.train",
    "evaluate": "motionparallax.apps.evaluate",
    "infer": "motionparallax.apps.infer",
    "depthmap": "motionparallax.apps.depthmap",
    "capture": "motionparallax.apps.capture",
}


def before_torch_training() -> None:
    """Process-wide settings of the training app, made before torch loads; an explicit setting wins.

    torch's OpenMP workers spin ~300k iterations after every parallel region (GEMMs), taking the cores that
    the native matching-pursuit kernel's threads need right after; a short spin keeps them free (measured with
    2 threads, B = 256: the kernel 22 → 13 ms a scale)."""
    if "torch" not in sys.modules:  # read by libgomp when torch loads: later it would only mislead
        os.environ.setdefault("GOMP_SPINCOUNT", "10000")


def check_command_line(config_name: str, argv: list[str] | None = None) -> None:
    """Exit 2 with one line if an override of ``argv`` (default ``sys.argv[1:]``) names no setting of the app.

    Skipped where the user brings their own configs (``--config-dir``/``--config-name``/``--config-path``)."""
    from hydra._internal.utils import get_args_parser

    from motionparallax.runtime.schema import ConfigError, check_overrides

    try:
        args, _ = get_args_parser().parse_known_args(sys.argv[1:] if argv is None else argv)
    except SystemExit:  # a malformed flag: Hydra's own parser says so when the app starts
        return
    if args.config_dir or args.config_name or args.config_path:
        return
    try:
        check_overrides(args.overrides, config_name, PROGS[config_name])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def run(config_name: str, main) -> None:
    """The command-line check, then the app's Hydra ``main``, SIGINT/SIGTERM as one line."""
    from motionparallax.runtime.signals import exit_at_once_on_signals, exit_on_signals

    with exit_on_signals():
        with exit_at_once_on_signals():
            check_command_line(config_name)
        main()


def run_module(config_name: str) -> None:
    """``python -m motionparallax.apps.<app>`` (called first thing in the app's ``__main__``) and the console
    scripts: the app's module imported under its own name — torch and Hydra load inside the signal guard — and
    its Hydra ``main`` run.  The rest of ``__main__`` then only defines names."""
    from motionparallax.runtime.signals import exit_at_once_on_signals, exit_on_signals

    with exit_on_signals():
        with exit_at_once_on_signals():  # torch, Hydra and the app load: nothing written yet
            if config_name == "config":
                before_torch_training()
            check_command_line(config_name)
            main = importlib.import_module(MODULES[config_name]).main
        main()


def train() -> None:
    run_module("config")


def evaluate() -> None:
    run_module("evaluate")


def infer() -> None:
    run_module("infer")


def depthmap() -> None:
    run_module("depthmap")


def capture() -> None:
    run_module("capture")
