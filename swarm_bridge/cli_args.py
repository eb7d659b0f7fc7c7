"""Shared argparse pieces of every command line (swarm-bridge's subcommands and swarm-sitl).

- `Parser`: an ArgumentParser whose errors (unknown flag, bad value, missing argument) are one
  line, raised as `UserError` (the dispatchers print it and exit 2), never the whole usage.
- `number(...)`: the one validating `type=` for float flags: NaN is never a value, inf only where
  the flag says so, and a range (`lo`, `hi`, open or closed at lo). `number(*LIMITS[field])`
  takes a scenario field's bounds, so a flag overriding a scenario value has the same range.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable

from swarm_bridge.errors import UserError

__all__ = ["Parser", "number", "positive", "non_negative"]


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (UserError) instead of usage + message + exit."""

    def error(self, message):
        raise UserError(message)


def number(lo: float | None = None, lo_open: bool = False, hi: float | None = None,
           allow_inf: bool = False) -> Callable[[str], float]:
    """An argparse `type` parsing a float in [lo, hi] (lo excluded if lo_open); finite unless allow_inf.

    The argument order is the scenario's LIMITS tuple order (lo, lo_open, hi, allow_inf)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise argparse.ArgumentTypeError(f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        if hi is not None and v > hi and not math.isinf(v):
            raise argparse.ArgumentTypeError(f"must be <= {hi:g}, got {v:g}")
        return v

    parse.__name__ = "number"  # argparse names the type in some messages
    return parse


def positive(hi: float | None = None) -> Callable[[str], float]:
    """A finite float > 0 (and <= hi)."""
    return number(0.0, True, hi)


def non_negative(hi: float | None = None) -> Callable[[str], float]:
    """A finite float >= 0 (and <= hi)."""
    return number(0.0, False, hi)
