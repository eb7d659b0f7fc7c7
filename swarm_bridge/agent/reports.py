"""What an agent tells the bus about itself: its Share, its State, and Events on flag edges.

Bus rates: a Share on a new camera message at most at [control] share_rate_hz (in camera time,
with half a camera period of slack: a 30 Hz camera gives exactly every 2nd one at 15 Hz); a State
at [control] state_rate_hz and on every change of its flags (the monitor counts failsafes on
their edges), each carrying the newest camera tick's latency not reported yet.
"""

from __future__ import annotations

import math
import time

from .. import setpoints as sp
from ..bus.schema import (
    MODE_MULTIROTOR, MODE_RIGID_BODY, STATE_ARMED, STATE_OFFBOARD, STATE_STALE, Camera, EventCode, Level, ShareEncoder,
    State,
)
from .core import TickResult

__all__ = ["Reporter"]

# (name, State bit, Event code, level) of the flags whose edges are reported as Events
_EDGES = (("stale", STATE_STALE, EventCode.STALE, Level.WARNING),
          ("min_separation", sp.FLAG_MIN_SEPARATION, EventCode.MIN_SEPARATION, Level.WARNING),
          ("geofence", sp.FLAG_GEOFENCE, EventCode.GEOFENCE, Level.WARNING),
          ("offboard", STATE_OFFBOARD, EventCode.MODE_CHANGE, Level.INFO))


_NAN3 = (math.nan,) * 3
_NAN4 = (math.nan,) * 4


def _unit(q) -> tuple:
    """q / |q| for a 4-sequence of floats (w, x, y, z); all NaN if |q| is 0 or not finite
    (what the receivers' unit-norm check then rejects, or reads as "not known" in a State)."""
    w, x, y, z = (float(c) for c in q)
    nrm = math.sqrt(w * w + x * x + y * y + z * z)
    if not 0.0 < nrm < math.inf:
        return _NAN4
    s = 1.0 / nrm
    return (w * s, x * s, y * s, z * s)


class Reporter:
    """Agent `a`'s Share, State and flag Events (it reads the agent; it owns only the rates)."""

    def __init__(self, agent, share_period: float, state_period: float) -> None:
        self.a = agent
        self.share_period = share_period
        self.state_period = state_period
        self.seq_share = 0
        self.seq_state = 0
        self._shared_cam_seq = -1
        self._t_share_cam = -math.inf  # camera stamp of the last Share published
        self._t_state = -math.inf  # sim time of the last State published, and its flags
        self._state_flags = -1
        self._active: dict[str, bool] = {}
        self._share_encoder = ShareEncoder()

    def flags_and_events(self, sp_flags: int, stale: bool) -> None:
        """The agent's State flags from the tick's setpoint and its vehicle; an Event per edge."""
        a = self.a
        link = a.link
        a.stream.check_pause(a.clock.speedup, time.monotonic())
        f = sp_flags & (sp.FLAG_HOLD | sp.FLAG_STALE | sp.FLAG_MIN_SEPARATION | sp.FLAG_GEOFENCE | sp.FLAG_SATURATED)
        if stale:
            f |= STATE_STALE
        if link.mode_is_offboard():
            f |= STATE_OFFBOARD
        if link.tel.armed:
            f |= STATE_ARMED
        a.flags = f | a.flight_flags
        for name, bit, code, level in _EDGES:
            on = bool(f & bit)
            if on == self._active.get(name, name == "offboard"):
                continue
            self._active[name] = on
            if name == "stale":
                a.event(EventCode.STALE if on else EventCode.RESUMED,
                        "measurements stale: holding" if on else "measurements fresh: resumed", level)
            elif name == "offboard":
                # ours: seen within 2 s after our stream resumed (HEARTBEAT at >= 1 Hz shows it)
                ours = not on and time.monotonic() - a.stream.mono_gap < 2.0
                if ours:
                    a.commander.note_mode_lost(time.monotonic())
                    a.stream.mono_gap = -math.inf  # one gap, one re-engagement
                a.event(code, f"mode {link.mode_name()}" + (f" after a {a.stream.gap_len:.2f} s setpoint gap of ours"
                        if ours else ""), Level.WARNING if not on else Level.INFO)
            else:
                a.event(code, f"{name} {'active' if on else 'cleared'}", level if on else Level.INFO)

    def state_due(self, t: float) -> bool:
        return self.a.flags != self._state_flags or t - self._t_state >= self.state_period

    def publish_share(self) -> None:
        """i's Share on a new camera message (the only time its content is new), at most at
        share_rate_hz in camera time."""
        a = self.a
        with a.inbox.lock:
            cam, rng = a.inbox.camera, a.inbox.rng
        # the attitude these bearings were measured in (the exposure's), else the autopilot's newest
        q = a.link.tel.q_ned_body if a.link is not None else None
        if q is not None and cam is not None and cam.q_ned_body is not None:
            q = cam.q_ned_body
        if cam is None or q is None or cam.seq == self._shared_cam_seq or cam.t_sim - self._t_share_cam < self.share_period:
            return
        self._shared_cam_seq = cam.seq
        self._t_share_cam = cam.t_sim
        # float32 on the MAVLink wire: renormalize to the schema's 1e-6
        msg = a.core.share_message(self.seq_share, a.now_sim(), _unit(q), cam, rng)
        if msg is None:
            return
        self.seq_share += 1
        a.bus.put_share(self._share_encoder.encode(msg))

    def publish_state(self, res: TickResult | None, latency: float = math.nan, period: float = math.nan,
                      cam: Camera | None = None, t: float | None = None) -> None:
        """One State; t: the sim time it counts for the State rate (None: not counted)."""
        a = self.a
        link = a.link
        tel = link.tel if link is not None else None
        q = _NAN4
        if tel is not None and tel.q_ned_body is not None:
            q = _unit(tel.q_ned_body)
        # every field given: encode() reads floats from any 3- or 4-sequence, no arrays are made
        if res is not None:
            s = res.setpoint
            cmd = (res.v_body_cmd, res.w_body_cmd, s.v_ned, s.yaw_rate if s.yaw_rate is not None else math.nan,
                   s.w_body if s.w_body is not None else _NAN3, res.max_bearing_error)
        else:
            cmd = (_NAN3, _NAN3, _NAN3, math.nan, _NAN3, math.nan)
        st = State(agent=a.i, seq=self.seq_state, t_sim=a.now_sim() if a.clock.seen else 0.0, t_wall=time.time(),
                   t_meas=cam.t_sim if cam is not None else math.nan,
                   p_ned=a._p_ned() if tel is not None and tel.p_ned is not None else _NAN3,
                   q_ned_body=q, v_body_cmd=cmd[0], w_body_cmd=cmd[1], sp_v_ned=cmd[2], sp_yaw_rate=cmd[3],
                   sp_body_rates=cmd[4], max_bearing_error=cmd[5], setpoints_sent=a.stream.sent, rejected=a.rejected,
                   stale=a.stale_ticks, dropped=a.dropped, flags=a.flags,
                   control_mode=MODE_MULTIROTOR if a.opts.mode == "multirotor" else MODE_RIGID_BODY,
                   flight_mode=link.mode_name() if link is not None and link.tel.heartbeats else "",
                   loop_latency=latency, loop_period=period)
        self.seq_state += 1
        if a.bus is not None:
            a.bus.put_state(st.encode())
        if t is not None:
            self._t_state, self._state_flags = t, a.flags
