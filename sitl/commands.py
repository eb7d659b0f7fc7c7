"""COMMAND_LONG / COMMAND_INT parameter ranges and MAV_RESULT values of the SITL stub's autopilots.

Each handled command declares the range of every parameter it uses (`Arg`); `check_params`
validates the seven parameters before the handler runs (DENIED when one is out of range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controllers.scenario import POSITION_LIMIT_M

__all__ = ["Arg", "check_params", "spec", "U8", "MSG_ID", "INTERVAL_US", "ALT_M", "ACCEPTED", "TEMP_REJECTED", "DENIED", "UNSUPPORTED", "FAILED"]

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class Arg:
    """The range of one used COMMAND_LONG / COMMAND_INT parameter (a float on the wire).

    `integer`: an enum or id, rounded to the nearest integer first (as PX4's `lroundf` and
    ArduPilot's casts take it), then checked against [lo, hi]. `nan`: NaN is allowed and passed
    through (MAVLink's "unset: use the default"). Infinite values are never in range.
    """

    lo: float
    hi: float
    integer: bool = False
    nan: bool = False


def check_params(spec: tuple, p) -> tuple | None:
    """The 7 params with each used one (spec[k] an Arg) checked and, if integer, converted to
    int; unused ones (spec[k] None) pass unchanged. -> None if any used param is out of range."""
    out = list(p)
    for k, a in enumerate(spec):
        if a is None:
            continue
        x = p[k]
        if math.isnan(x):
            if not a.nan:
                return None
            continue
        if not math.isfinite(x):
            return None
        if a.integer:
            x = int(round(x))
        if not a.lo <= x <= a.hi:
            return None
        out[k] = x
    return tuple(out)


U8 = Arg(0, 255, integer=True)
MSG_ID = Arg(0, (1 << 24) - 1, integer=True)  # MAVLink 2 message ids are 24 bits
INTERVAL_US = Arg(-1.0, 3.6e9)  # -1 off, 0 default, else up to an hour between messages
ALT_M = Arg(-POSITION_LIMIT_M, POSITION_LIMIT_M, nan=True)  # NaN: the autopilot's default altitude


def spec(**used: Arg) -> tuple:
    """A 7-parameter spec from p1=..., p7=... (unused parameters: None, ignored as autopilots do)."""
    return tuple(used.get(f"p{k}") for k in range(1, 8))


