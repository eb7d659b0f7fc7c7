"""When an agent ticks: sim time from the bus Clock, and control slots on the camera's grid.

Pure: every method takes the time it needs (`mono`: time.monotonic() s, `wall`: time.time() s),
so both classes are tested without a clock and a host can pace many agents from one loop.

- `SimClock`: the bus Clock (10 Hz in a rehearsal) extrapolated in between at its speedup, for
  at most 1.5 Clock periods (a SITL that slips or stalls stops the estimate there instead of it
  running ahead: the estimate never goes back, so running ahead would pause the slots until the
  SITL caught up). A Clock far ahead of that extrapolation is a jump: dropped and counted, adopted
  only when the next Clocks confirm it (swarm_bridge.bus.timegate).
- `Pacer`: control slots of 1/rate_hz in sim time, centred on the camera's sampling grid
  (slot = round((t - t_ref) / period)), at most one tick per slot. A fresh camera message ticks at
  once if its slot has not ticked yet (latency); a slot that saw none is filled by a clock tick
  when the next slot begins. So the loop runs at exactly rate_hz per sim second with a 30 Hz or a
  50 Hz camera, and a camera at the loop rate always triggers its own tick. Without a sim clock
  on the bus (the field) the same slots run on the wall clock.
"""

from __future__ import annotations

import math

from ..bus.timegate import TimeGate

__all__ = ["SimClock", "Pacer"]


class SimClock:
    """Sim time as one agent knows it from the Clocks it received."""

    EXTRAPOLATE_PERIODS = 1.5
    # sim seconds a Clock (or a camera stamp) may lead the wall-clock extrapolation of the last
    # Clock before it counts as a jump: far above any SITL catch-up burst or scheduling stall
    JUMP_S = 5.0

    def __init__(self) -> None:
        self.t_clock = -math.inf  # latest sim time from a Clock
        self.t_clock_mono = -math.inf  # monotonic time it was published (estimated at receipt)
        self.period = 0.1  # sim s between Clocks (measured from them)
        self.speedup = 1.0  # sim s per wall s, from the Clock
        self.seen = False
        self.gate = TimeGate(self.JUMP_S, confirm=3, sources=False)
        self._t_hi = -math.inf  # the largest time now() returned (it never goes back)

    def expected(self, mono: float) -> float | None:
        """Where the last Clock and the wall clock put sim time now (None before any Clock)."""
        if not math.isfinite(self.t_clock):
            return None
        return self.t_clock + max(0.0, mono - self.t_clock_mono) * self.speedup

    def check(self, t_sim: float, mono: float) -> str:
        """The time gate's verdict on a Clock's t_sim (OK, JUMP or ADOPTED)."""
        return self.gate.check(t_sim, ref=self.expected(mono))

    def adopt(self, t_sim: float, speedup: float, t_wall_pub: float, mono: float, wall: float) -> None:
        """A Clock that passed the gate. It waited in the queue until the drain: its publish time
        is the publisher's stamp on the same machine, at most 0.1 s back."""
        if t_sim > self.t_clock:
            if math.isfinite(self.t_clock) and t_sim - self.t_clock < 1.0:
                self.period = t_sim - self.t_clock  # the spacing the SITL publishes at
            self.t_clock = t_sim
            waited = min(max(wall - t_wall_pub, 0.0), 0.1) if t_wall_pub > 0 else 0.0
            self.t_clock_mono = mono - waited
        self.seen = True
        if speedup > 0 and math.isfinite(speedup):
            self.speedup = speedup

    def now(self, mono: float, t_camera: float = -math.inf) -> float:
        """Sim time: the last Clock extrapolated at its speedup, never decreasing and never behind
        the newest camera stamp; without a Clock (the field) the monotonic clock itself."""
        if not self.seen:
            return mono
        dt_sim = min((mono - self.t_clock_mono) * self.speedup, self.EXTRAPOLATE_PERIODS * self.period)
        t = max(self.t_clock + dt_sim, t_camera, self._t_hi)
        self._t_hi = t
        return t

    def quiet_s(self, mono: float) -> float:
        """Wall seconds since the last Clock was published (a stalled or gone SITL)."""
        return mono - self.t_clock_mono


class Pacer:
    """The control-slot grid of one agent. `due(...)` says whether a tick is due and for which
    slot; the caller calls `take(slot)`, ticks and calls `tick_done(mono)`; `wait_s(...)` is how long it may wait."""

    STALL_S = 0.5  # a sim clock quiet this long: hold setpoints keep flowing on the wall clock
    # camera stamps at least this many periods apart are two control periods' cameras (free-running
    # cameras at the control rate: 1 period apart; a camera twice as fast: 0.5)
    NEXT_CAMERA_PERIODS = 0.75

    def __init__(self, period: float) -> None:
        self.period = float(period)
        self.t_ref: float | None = None  # grid origin: the first camera's t_sim (or its receipt time)
        self.last_slot = -(1 << 62)  # the last slot that ticked
        self.owed_fill = False
        self.t_tick_mono = -math.inf  # when the last tick ran
        self.t_camera = -math.inf  # the stamp of the last camera that ticked

    def anchor(self, t: float) -> None:
        """Centre the grid on the first camera (later calls change nothing)."""
        if self.t_ref is None:
            self.t_ref = t

    def slot(self, t: float) -> int:
        t_ref = self.t_ref if self.t_ref is not None else 0.0
        return math.floor((t - t_ref) / self.period + 0.5)

    def camera_slot(self, s: int, t_camera: float) -> int | None:
        """The slot a fresh camera (stamp t_camera) ticks in at now-slot s; None: it waits.

        Its own slot s if that has not ticked. If the last camera ticked in s, this one is the
        next period's when its stamp is NEXT_CAMERA_PERIODS after that one's: it takes slot s + 1
        at once (at most one slot ahead of now). Sim time from the Clocks runs a few ms ahead of
        the camera stamps at times; near a slot boundary that puts two cameras in one slot, and
        without this the second would wait up to a period for the next boundary."""
        if s > self.last_slot:
            return s
        if s == self.last_slot and t_camera - self.t_camera >= self.NEXT_CAMERA_PERIODS * self.period:
            return s + 1
        return None

    def due(self, s: int, camera_ready: bool, clock_seen: bool, clock_quiet_s: float, mono: float) -> tuple[str, int]:
        """s: the slot of now (or camera_slot's for a camera); camera_ready: a camera message not
        used yet, fresh, with a slot (camera_slot). -> (reason, slot): reason "" when nothing is due."""
        if camera_ready:
            # slot s-1 went unticked (this process was late to see the clock): its tick follows
            # right after this one, so the rate holds while the camera keeps its latency
            self.owed_fill = s - 1 > self.last_slot
            return "camera", s
        if self.owed_fill:
            self.owed_fill = False
            return "fill", self.last_slot
        if s - 1 > self.last_slot:
            return "clock" if clock_seen else "wall", s - 1
        # the sim clock stalled (SITL paused or gone): keep hold setpoints flowing on the wall clock
        if clock_seen and clock_quiet_s > self.STALL_S and mono - self.t_tick_mono >= self.period:
            return "wall", self.last_slot
        return "", self.last_slot

    def take(self, slot: int) -> None:
        """The caller ticks `slot` now."""
        self.last_slot = slot

    def tick_done(self, mono: float, t_camera: float | None = None) -> float:
        """The tick ran at `mono` (on a new camera stamped t_camera). -> wall seconds since the
        previous one (NaN: the first)."""
        if t_camera is not None:
            self.t_camera = t_camera
        period = mono - self.t_tick_mono if math.isfinite(self.t_tick_mono) else math.nan
        self.t_tick_mono = mono
        return period

    def wait_s(self, t_sim: float, speedup: float, clock_seen: bool, clock_quiet_s: float, mono: float) -> float:
        """Wall seconds until the next slot boundary (a camera wakes the agent earlier), at most
        0.25 s. t_sim: now in sim time (the monotonic clock without a sim clock)."""
        if self.owed_fill:
            return 0.0  # the owed tick goes out right away
        t_ref = self.t_ref if self.t_ref is not None else 0.0
        t_next = t_ref + (self.last_slot + 1.5) * self.period
        if clock_seen and clock_quiet_s <= self.STALL_S:
            return max(0.0, min(0.25, (t_next - t_sim) / max(speedup, 1e-3)))
        if clock_seen:
            return max(0.0, min(0.25, self.t_tick_mono + self.period - mono))
        return max(0.0, min(0.25, t_next - mono))
