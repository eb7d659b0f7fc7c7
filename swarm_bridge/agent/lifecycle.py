"""The vehicle lifecycle: the phases an agent takes its vehicle through, as explicit machines.

`Phases` is the machine both lifecycles share (the phase, when each began, how long each
took). `Startup` is a formation rehearsal's (the vehicle is already flying, or is the stub):

    CONNECT -> TELEMETRY -> MEASUREMENTS -> HOLD -> MODE -> [ARM] -> CONTROL

- CONNECT: the vehicle's HEARTBEAT. TELEMETRY: attitude and position at >= the loop rate
  (a refusal is reported, not fatal: the vehicle may stream anyway).
- MEASUREMENTS: own camera and attitude fresh; the neighbours' Shares, up to a grace period.
- HOLD: hold setpoints streamed before the mode switch (PX4 refuses OFFBOARD without them).
- MODE: OFFBOARD / GUIDED requested, confirmed from HEARTBEAT. ARM (--arm): the same for arming.
- CONTROL: the agent's control loop, until it is stopped.

A whole flight (preflight, takeoff, waiting for the swarm, landing) is `swarm_bridge.flight.Flight`,
a `Phases` too; it takes over after TELEMETRY. `Commander` runs what both need around commands:
COMMAND_LONG with hold setpoints streaming while it waits for the ACK (PX4 drops offboard
otherwise), confirmation from HEARTBEAT, and re-engaging the mode after our own setpoint gap.
"""

from __future__ import annotations

import time

from ..bus.schema import EventCode, Level
from .link import attitude_of

__all__ = ["Phases", "Startup", "Commander", "Stopped"]


class Stopped(Exception):
    """The agent was asked to stop (SIGINT / SIGTERM): unwinds to its teardown."""


class Phases:
    """A phase machine: `enter(phase)` moves on (phases in `PHASES`), `t_phase` their starts."""

    PHASES: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.phase = ""
        self.t_phase: dict[str, float] = {}  # phase -> monotonic start

    def enter(self, phase: str, text: str = "") -> None:
        if phase not in self.PHASES:
            raise ValueError(f"phase {phase!r}: one of {', '.join(self.PHASES)}")
        self.phase = phase
        self.t_phase[phase] = time.monotonic()

    def phase_durations(self) -> dict[str, float]:
        """Wall seconds spent in each phase entered so far (the last one up to now)."""
        order = [p for p in self.PHASES if p in self.t_phase]
        out = {}
        for k, p in enumerate(order):
            end = self.t_phase[order[k + 1]] if k + 1 < len(order) else time.monotonic()
            out[p] = round(end - self.t_phase[p], 3)
        return out


class Commander:
    """Commands to agent `a`'s vehicle while its setpoint stream and bus keep going."""

    REENGAGE_MAX = 5
    ACK_TIMEOUT_S = 1.5  # a re-engage request unanswered this long is sent again (3 sends in all)
    ACK_SENDS = 3

    def __init__(self, agent) -> None:
        self.a = agent
        self.reengaged = 0
        self.mono_dropped: float | None = None  # when the vehicle left OFFBOARD/GUIDED after our gap
        self.request: tuple[float, int] | None = None  # the re-engage request in flight: (sent, sends)

    def stream_hold(self, duration_s: float, min_msgs: int) -> None:
        """Hold setpoints (and Shares) for duration_s and at least min_msgs of them."""
        a = self.a
        t0 = time.monotonic()
        sent = 0
        gap = min(a._hold_gap(), duration_s / max(min_msgs, 1))
        while sent < min_msgs or time.monotonic() - t0 < duration_s:
            a._send_hold()
            a.reporter.publish_share()
            sent += 1
            t_next = time.monotonic() + gap
            while time.monotonic() < t_next:
                a._service(wait_s=max(0.0, t_next - time.monotonic()))

    def command(self, fn, what: str) -> int:
        """fn(between=...) sends a COMMAND_LONG and waits for its ACK; hold setpoints keep
        streaming meanwhile (PX4 drops offboard otherwise) and a stop request ends the wait."""
        a = self.a
        t_hold = [time.monotonic()]

        def between() -> None:
            if time.monotonic() - t_hold[0] >= a._hold_gap():
                a._send_hold()
                t_hold[0] = time.monotonic()
            if a._stop.is_set():
                raise Stopped()

        return fn(between=between)

    def until_accepted(self, fn, what: str, tries: int = 3) -> None:
        """`command(fn)` until ACCEPTED, hold setpoints streamed between tries (DENIED when a
        starved stream looked stale to the autopilot); LinkError after `tries` refusals."""
        from ..mavlink_link import LinkError, mavlink

        for _ in range(tries):
            res = self.command(fn, what)
            if res == mavlink.MAV_RESULT_ACCEPTED:
                return
            self.stream_hold(0.5, 5)
        raise LinkError(f"{what} refused (result {res})")

    def confirm(self, pred, timeout_s: float = 5.0) -> bool:
        """pred() on a HEARTBEAT received after now, hold setpoints streaming meanwhile."""
        a = self.a
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if a.link.tel.t_heartbeat >= t0 - 1e-9 and pred():
                return True
            a._send_hold()
            t_next = time.monotonic() + a._hold_gap()
            while time.monotonic() < t_next:
                a._service(wait_s=max(0.0, t_next - time.monotonic()))
        return False

    def note_mode_lost(self, mono: float) -> None:
        """The vehicle left OFFBOARD/GUIDED right after our own setpoint gap."""
        self.mono_dropped = mono

    def maybe_reengage(self) -> None:
        """The vehicle left OFFBOARD/GUIDED right after *our* setpoint stream paused (this process
        was starved): once setpoints have flowed again for 1 s, ask for the mode again, and after
        a refusal (PX4 denies OFFBOARD when the stream paused again meanwhile) 1 s later again, up
        to REENGAGE_MAX requests. A mode change without such a gap (a pilot, a GCS) is respected
        and only reported. Called every control step, it never waits: the request goes out and
        its COMMAND_ACK is read at a later step (a loop that waited for it would starve its own
        stream, and in a host every other agent's)."""
        a = self.a
        link = a.link
        if self.request is not None:
            self._check_request(link)
            return
        if self.mono_dropped is None or not a.opts.reengage:
            return
        if link.mode_is_offboard():
            self.mono_dropped = None
            return
        if time.monotonic() - max(self.mono_dropped, a.stream.mono_gap) < 1.0 or self.reengaged >= self.REENGAGE_MAX:
            return
        self.reengaged += 1
        self.mono_dropped = None
        self._send_request(link, 1)

    def _send_request(self, link, sends: int) -> None:
        from ..mavlink_link import LinkError

        try:
            link.send_offboard_request(confirmation=sends - 1)
        except LinkError as e:
            self._request_done(str(e))
            return
        self.request = (time.monotonic(), sends)

    def _check_request(self, link) -> None:
        from ..mavlink_link import mavlink

        t_sent, sends = self.request
        ack = link.tel.acks.get(mavlink.MAV_CMD_DO_SET_MODE)
        if ack is not None and ack[1] >= t_sent:
            self._request_done(ack[0])
        elif time.monotonic() - t_sent >= self.ACK_TIMEOUT_S:
            if sends < self.ACK_SENDS:
                self._send_request(link, sends + 1)
            else:
                self._request_done(f"no COMMAND_ACK after {sends} tries")

    def _request_done(self, res) -> None:
        from ..mavlink_link import mavlink

        self.request = None
        ok = res == mavlink.MAV_RESULT_ACCEPTED
        if not ok:
            self.mono_dropped = time.monotonic()  # still ours to re-engage: the next try in 1 s
        self.a.event(EventCode.MODE_CHANGE, f"re-engage {self.reengaged}/{self.REENGAGE_MAX}: mode request "
                     f"{'accepted' if ok else f'failed ({res})'}", Level.WARNING)


class Startup(Phases):
    """A formation rehearsal's lifecycle of agent `a` (see the module docstring)."""

    PHASES = ("connect", "telemetry", "measurements", "hold", "mode", "arm", "control")
    SHARES_GRACE_S = 3.0  # own measurements fresh this long: go on without a missing neighbour

    def __init__(self, agent) -> None:
        super().__init__()
        self.a = agent

    def run(self) -> int | None:
        from ..mavlink_link import LinkError, mavlink

        a = self.a
        o, link, cmd = a.opts, a.link, a.commander
        self.enter("connect")
        autopilot = link.wait_heartbeat(o.connect_timeout_s, stop=a._stop.is_set)
        a.event(EventCode.GENERIC, f"vehicle sysid {link.target_system} autopilot {autopilot} mode {link.mode_name()}")
        self.enter("telemetry")
        rate = max(50.0, 1.0 / a.period)
        for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            try:
                res = link.request_message_interval(msg_id, rate)
                if res != mavlink.MAV_RESULT_ACCEPTED:
                    a.event(EventCode.GENERIC, f"SET_MESSAGE_INTERVAL {msg_id}: result {res}", Level.WARNING)
            except LinkError as e:
                a.event(EventCode.GENERIC, str(e), Level.WARNING)
            a._service()
        if a.flying:  # a whole flight: its phases run the rest (swarm_bridge.flight)
            from ..flight import Flight

            a.flight = Flight(a, a.flight_plan, o.origin)
            return a.flight.run()
        self.enter("measurements")
        self.wait_measurements()
        if link.profile.yaw_behavior_param is not None and o.mode == "rigid-body":
            self.own_heading(link.profile.yaw_behavior_param)
        self.enter("hold")
        cmd.stream_hold(o.hold_before_mode_s, o.hold_min_messages)
        self.enter("mode")
        if not link.mode_is_offboard():
            cmd.until_accepted(link.request_offboard, "DO_SET_MODE")
        if not cmd.confirm(link.mode_is_offboard):
            raise LinkError(f"mode not confirmed by HEARTBEAT (custom_mode {link.tel.custom_mode})")
        a.event(EventCode.MODE_CHANGE, f"mode {link.mode_name()} confirmed")
        if o.arm and not link.tel.armed:
            self.enter("arm")
            cmd.until_accepted(link.arm, "arm")
            if not cmd.confirm(lambda: link.tel.armed):
                raise LinkError("arming not confirmed by HEARTBEAT")
            a.event(EventCode.ARMED, "armed (confirmed by HEARTBEAT)")
        self.enter("control")
        a._control_loop()
        return None

    def wait_measurements(self) -> None:
        """Own camera + attitude fresh; the neighbours' Shares too, or SHARES_GRACE_S after."""
        from ..mavlink_link import LinkError

        a = self.a
        t0 = time.monotonic()
        t_own = None
        while True:
            a._service(wait_s=0.05)
            a.reporter.publish_share()
            own_ok = attitude_of(a.link.tel) is not None and not a.inbox.stale()
            if own_ok and t_own is None:
                t_own = time.monotonic()
            if own_ok:
                fresh = a.inbox.fresh_shares(a.inbox.t_received())
                if all(j in fresh for j in a.core.tab.neighbours) or time.monotonic() - t_own > self.SHARES_GRACE_S:
                    return
            if time.monotonic() - t0 > a.opts.connect_timeout_s and t_own is None:
                raise LinkError(f"no fresh measurements / attitude within {a.opts.connect_timeout_s:g} s")

    def own_heading(self, param: str) -> None:
        """ArduCopter turns to face its travel direction when a velocity setpoint ignores yaw
        (WP_YAW_BEHAVIOR != 0), overriding the rigid-body mode's #82 body rates: own the heading
        (the profile names the parameter)."""
        from ..mavlink_link import LinkError, mavlink

        a = self.a
        try:
            got = a.link.set_param(param, 0, mavlink.MAV_PARAM_TYPE_INT8)
            if got != 0:
                a.event(EventCode.GENERIC, f"{param} stays {got:g}: the heading may follow travel", Level.WARNING)
        except LinkError as e:
            a.event(EventCode.GENERIC, f"{e}: the heading may follow travel", Level.WARNING)

