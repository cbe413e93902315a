"""Options shared by several commands (simulate, launch, analyze), in a module of their own so
that the command modules do not import the entry point (cli/app.py) that imports them."""
from __future__ import annotations

import argparse
import math

__all__ = ["add_tracking_options", "tracking_args"]


def add_tracking_options(p: argparse.ArgumentParser) -> None:
    """--tracking-tol / --tracking-settle: simulate, launch and analyze alike."""
    p.add_argument("--tracking-tol", type=float, metavar="TOL",
                   help="largest |y - y_r| after the last fault that counts as tracking "
                        "(default: the scenario's tracking.tolerance, 0.02 unless set)")
    p.add_argument("--tracking-settle", type=float, metavar="S",
                   help="settling window after the last fault before tracking is judged [s] "
                        "(default: the scenario's tracking.settle, 1 s unless set)")


def tracking_args(args) -> tuple:
    """The tracking overrides of the command line, checked (a ConfigError naming the option)."""
    from hyst_adaptive.core.config import ConfigError
    tol, settle = getattr(args, "tracking_tol", None), getattr(args, "tracking_settle", None)
    if tol is not None and not (math.isfinite(tol) and tol > 0):
        raise ConfigError(f"--tracking-tol: must be a number > 0, got {tol:g}")
    if settle is not None and not (math.isfinite(settle) and settle >= 0):
        raise ConfigError(f"--tracking-settle: must be a number >= 0, got {settle:g}")
    return tol, settle
