"""Bounded, monotonic acceptance of sim timestamps read from the bus.

Every consumer of `t_sim` (the agent's Clock, the monitor's States, the recorder) keeps a
reference time and asks `TimeGate.check(t, source)` before letting a timestamp move it on:

- `t` within `max_jump_s` of the reference (or behind it): "ok"; the reference becomes
  max(reference, t) (never decreases).
- `t` further ahead: a *time jump*. It is counted (`jumps`) and dropped ("jump"), unless it is
  confirmed: `confirm` timestamps from `confirm` distinct sources (or, with `sources=False`,
  `confirm` consecutive ones), each within `max_jump_s` of the first jumped one. The timestamp
  that completes the confirmation returns "adopted": the reference moves to it and the caller
  re-anchors (the monitor skips its grid across the gap; nothing loops over the jumped time).

So one forged or corrupted timestamp (one Clock a day ahead, one State at +1e5 s) changes
nothing but a counter, while a genuine jump of the whole swarm's clock (a restarted or
fast-forwarded simulator) is followed after `confirm` messages. Work per call is O(confirm).
"""

from __future__ import annotations

import math
from typing import Hashable

__all__ = ["TimeGate", "OK", "JUMP", "ADOPTED"]

OK, JUMP, ADOPTED = "ok", "jump", "adopted"


class TimeGate:
    """See the module docstring. max_jump_s: sim seconds a timestamp may lead the reference."""

    def __init__(self, max_jump_s: float, confirm: int = 3, sources: bool = True) -> None:
        if not (max_jump_s > 0 and math.isfinite(max_jump_s)):
            raise ValueError(f"max_jump_s must be a positive number, got {max_jump_s!r}")
        self.max_jump_s = float(max_jump_s)
        self.confirm = max(1, int(confirm))
        self.sources = bool(sources)
        self.t_ref = -math.inf
        self.jumps = 0  # timestamps dropped as jumps
        self.adopted = 0  # confirmed jumps
        self.last_jump: tuple[float, float] | None = None  # (from, to) of the last adopted jump
        self._cand_t = math.nan
        self._cand_src: list = []

    def check(self, t: float, source: Hashable = None, ref: float | None = None) -> str:
        """Classify timestamp `t` from `source` against `ref` (default: the gate's own reference,
        the newest accepted time). Returns OK, JUMP (dropped, counted) or ADOPTED."""
        if not math.isfinite(t):
            self.jumps += 1
            return JUMP
        r = self.t_ref if ref is None else max(ref, self.t_ref)
        if not math.isfinite(r) or t <= r + self.max_jump_s:
            self.t_ref = max(self.t_ref, t)
            if self._cand_src:  # the old timeline goes on: a pending candidate loses one vote
                self._cand_src.pop(0)
            return OK
        if self._cand_src and abs(t - self._cand_t) <= self.max_jump_s:
            if not self.sources or source not in self._cand_src:
                self._cand_src.append(source)
        else:
            self._cand_t, self._cand_src = t, [source]
        if len(self._cand_src) >= self.confirm:
            self.last_jump = (r, t)
            self.t_ref = t
            self.adopted += 1
            self._cand_src = []
            return ADOPTED
        self.jumps += 1
        return JUMP
