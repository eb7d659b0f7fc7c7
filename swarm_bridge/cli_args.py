"""Shared argparse pieces of every command line (swarm-bridge's subcommands and swarm-sitl).

- `Parser`: an ArgumentParser whose errors (unknown flag, bad value, missing argument) are one
  line, raised as `UserError` (the dispatchers print it and exit 2), never the whole usage.
- `check_memory(nbytes, what)`: refuse, before allocating, what cannot fit in memory.
- `check_output_file(path, flag)`: an output file whose directory exists (nothing is created).
- `number(...)`: the one validating `type=` for float flags: NaN is never a value, inf only where
  the flag says so, and a range (`lo`, `hi`, open or closed at lo). `number(*LIMITS[field])`
  takes a scenario field's bounds, so a flag overriding a scenario value has the same range.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Callable

from swarm_bridge.errors import UserError

__all__ = ["Parser", "number", "positive", "non_negative", "integer", "port", "check_memory", "check_output_file",
           "check_run_id", "parse_origin", "parse_vehicle_urls"]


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


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse `type` parsing an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if lo is not None and v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


def port(text: str) -> int:
    """An argparse `type`: a TCP/UDP port 1..65535."""
    return integer(1, 65535)(text)


def check_run_id(run_id: str, flag: str = "--run-id") -> str:
    """run_id if it is a valid bus run id (swarm_bridge.bus.keys), else UserError naming the flag."""
    from swarm_bridge.bus.keys import check_run_id as check

    try:
        return check(run_id)
    except ValueError as e:
        raise UserError(f"{flag}: {e}") from None


def parse_origin(text: str | None, flag: str = "--origin"):
    """'LAT,LON,ALT' (degrees, metres AMSL) -> controllers.geodesy.Geodetic (None for None);
    UserError naming the flag."""
    if text is None:
        return None
    from controllers.geodesy import Geodetic

    try:
        return Geodetic.parse(text)
    except ValueError as e:
        raise UserError(f"{flag}: {e}") from None


def parse_vehicle_urls(items: list[str], flag: str) -> dict[int, str]:
    """Repeated `I=URL` flag values (I the 0-based vehicle id) -> {I: URL}; UserError naming the
    flag for a malformed item or an id given twice."""
    out: dict[int, str] = {}
    for it in items:
        i, sep, url = it.partition("=")
        if not sep or not i.strip().isdigit() or not url:
            raise UserError(f"{flag} {it!r}: expected I=URL (I the 0-based vehicle id)")
        if int(i) in out:
            raise UserError(f"{flag}: vehicle {int(i)} given twice")
        out[int(i)] = url
    return out


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux), None where it is not known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(nbytes: int, what: str, fraction: float = 0.8) -> None:
    """UserError if `what` needs more than `fraction` of the memory available now."""
    avail = available_memory_bytes()
    if avail is not None and nbytes > fraction * avail:
        raise UserError(f"{what} needs about {nbytes / 2**30:.3g} GiB of memory, "
                        f"{avail / 2**30:.3g} GiB available: use fewer runs, a shorter duration or a larger step")


def check_output_file(path: str, flag: str) -> Path:
    """`path` as an output file: its directory must exist and be writable, and it must not be a
    directory. Nothing is created here. -> Path."""
    p = Path(path)
    parent = p.parent
    if p.is_dir():
        raise UserError(f"{flag} {path}: is a directory")
    if not parent.is_dir():
        raise UserError(f"{flag} {path}: directory {str(parent) or '.'} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{flag} {path}: directory {parent} is not writable")
    return p
