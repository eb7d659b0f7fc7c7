"""`LiveTable`: the rehearsal's live text table (one line per period, or a redrawn block on a tty).
"""

from __future__ import annotations

import io
import math
import sys
import time
from typing import TYPE_CHECKING, Callable, TextIO

from .monitor_samples import FLAG_NAMES, FLAGS, LinkFigures

if TYPE_CHECKING:
    from .monitor import MonitorCore


# ---------------------------------------------------------------- live table

class LiveTable:
    """Render the monitor ~2 Hz: redraws in place on a TTY, plain lines otherwise.

    TTY: a header line, one line per agent (t_sim, own bearing error, flags, counters, latency)
    and a link-health footer, redrawn with cursor-up escapes. Not a TTY: one summary line per
    refresh (sim time, max bearing error, worst agent, n reporting, link health).
    """

    def __init__(self, stream: TextIO | None = None, period_s: float = 0.5, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.stream = stream if stream is not None else sys.stderr
        self.period_s = period_s
        self.tty = bool(tty if tty is not None else getattr(self.stream, "isatty", lambda: False)())
        self.clock = clock
        self._next = -math.inf
        self._drawn_lines = 0

    def maybe_render(self, core: MonitorCore, t_sim: float | None = None, force: bool = False) -> bool:
        now = self.clock()
        if not force and now < self._next:
            return False
        self._next = now + self.period_s
        text = self.render_tty(core) if self.tty else self.render_line(core, t_sim)
        try:
            if self.tty and self._drawn_lines:
                self.stream.write(f"\x1b[{self._drawn_lines}F\x1b[J")
            self.stream.write(text + "\n")
            self.stream.flush()
        except (BrokenPipeError, ValueError):
            return False
        self._drawn_lines = text.count("\n") + 1 if self.tty else 0
        return True

    @staticmethod
    def _health(lf: LinkFigures) -> str:
        lat = (f"lat p50 {lf.latency_p50_ms:.1f} p99 {lf.latency_p99_ms:.1f} ms"
               if math.isfinite(lf.latency_p50_ms) else "lat -")
        return (f"sp {lf.setpoints_sent} drop {lf.measurements_dropped} rej {lf.payloads_rejected} "
                f"failsafe {lf.failsafe_events} {lat}")

    def render_line(self, core: MonitorCore, t_sim: float | None = None) -> str:
        lf = core.link()
        row = core.rows[-1] if core.rows else None
        t = row.t_sim if row else (t_sim if t_sim is not None and math.isfinite(t_sim) else float("nan"))
        if row is None:
            got = int(core._ever.sum())
            return f"t={t:7.2f}s  waiting for agents ({got}/{core.n} reporting)  {self._health(lf)}"
        return (f"t={row.t_sim:7.2f}s  max bearing err {row.bearing_error:.4f}  worst agent {row.worst_agent}  "
                f"shape {row.shape_error:.4f}  scale {row.scale:.3f}  agents {row.n_reporting}/{core.n}  "
                f"{self._health(lf)}")

    def render_tty(self, core: MonitorCore) -> str:
        buf = io.StringIO()
        buf.write(self.render_line(core) + "\n")
        buf.write(f"{'agent':>5} {'t_sim':>8} {'own err':>8} {'sp sent':>8} {'drop':>6} {'rej':>5} "
                  f"{'lat ms':>7}  flags\n")
        for i, s in enumerate(core.latest()):
            if s is None:
                buf.write(f"{i:>5} {'-':>8}\n")
                continue
            flags = ",".join(n for n in FLAG_NAMES if s.flags & FLAGS[n]) or "-"
            lat = f"{s.latency_s * 1e3:7.2f}" if math.isfinite(s.latency_s) else f"{'-':>7}"
            err = f"{s.own_bearing_error:8.4f}" if math.isfinite(s.own_bearing_error) else f"{'-':>8}"
            buf.write(f"{i:>5} {s.t_sim:8.2f} {err} {s.setpoints_sent:8d} {s.measurements_dropped:6d} "
                      f"{s.payloads_rejected:5d} {lat}  {flags}\n")
        return buf.getvalue().rstrip("\n")
