"""What one agent has received from the bus: its own newest Camera and Range, its neighbours'
Share entries about it, the other vehicles' State flags (a flight's quorum) and the sim clock.

Only the camera, which starts a tick, is handled in zenoh's receiving thread (`on_camera`:
check, copy, wake); the other handlers run on the agent's thread when it drains the bus after a
tick's send. Every handler checks that a message is this agent's (its id, its key): a process
hosting several agents hands each message only to the agents subscribed to its key, and each of
them keeps it only if it is its own. A neighbour's Share comes digested once per process
(`ShareDigest`: its sender checked against its key), and each agent keeps the entry about itself.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

import numpy as np

from ..bus import keys
from ..bus.schema import Camera, Clock, EventCode, Level, Range, ShareColumns, State
from ..bus.timegate import ADOPTED, JUMP
from .core import AgentCore, ShareEntry, quat_to_rows
from .pacer import Pacer, SimClock

__all__ = ["Inbox", "ShareDigest"]


class ShareDigest:
    """Neighbour j's Share as a process reads it once for all the agents it hosts: j checked
    against the key it came on, R_j (body FRD of j -> NED) computed once (read-only: every
    hosted agent's entry holds the same one), and each agent's `entry(i)` cut from it on demand
    (a Share is a handful of entries, one per out-edge of j)."""

    __slots__ = ("msg", "j", "R_rows", "R_j", "b_rows")

    def __init__(self, msg: ShareColumns) -> None:
        self.msg = msg
        self.j = msg.agent
        rows = quat_to_rows(msg.q_ned_body)
        self.R_rows = tuple(tuple(r) for r in rows)
        self.R_j = np.array(rows)
        self.R_j.flags.writeable = False
        self.b_rows: np.ndarray | None = None

    @classmethod
    def of(cls, msg: ShareColumns, key: str) -> "ShareDigest | None":
        """The digest of a Share received on `key` (None: its sender is not the key's agent)."""
        return cls(msg) if keys.agent_from_key(key) == msg.agent else None

    def entry(self, i: int) -> ShareEntry | None:
        """What agent i needs of it (None: j says nothing of i): ShareEntry of edge (j, i)."""
        m = self.msg
        e = m.row(i)
        if e < 0:
            return None
        if self.b_rows is None:
            k = m.count
            self.b_rows = np.array(m.columns[:3 * k]).reshape(k, 3)
            self.b_rows.flags.writeable = False
        b = m.b_of(e)
        return ShareEntry(j=self.j, t_meas=m.t_meas, R_j=self.R_j, b=self.b_rows[e], r=m.r_of(e), flags=m.flags_of(e),
                          R_rows=self.R_rows, b_list=list(b))


class Inbox:
    """Agent i's latest bus data (written under `lock`: the camera arrives on zenoh's thread).

    stale_after: sim s after which its own camera is stale; share_stale_after: the same for a
    neighbour's Share. `wake()` is called on every accepted camera; `event(code, text, level)`
    reports clock jumps."""

    def __init__(self, core: AgentCore, clock: SimClock, pacer: Pacer, stale_after: float, share_stale_after: float,
                 wake: Callable[[], None], event: Callable[..., None]) -> None:
        self.core = core
        self.i = core.i
        self.clock = clock
        self.pacer = pacer
        self.stale_after = stale_after
        self.share_stale_after = share_stale_after
        self.wake = wake
        self.event = event
        self.lock = threading.Lock()
        self.camera: Camera | None = None
        self.rng: Range | None = None
        self.shares: dict[int, ShareEntry] = {}
        self.peer_states: dict[int, tuple[int, float]] = {}  # j -> (State flags, monotonic receipt)
        self.cam_recv_mono = -math.inf
        self.time_jumps = 0  # Clocks / camera stamps dropped as time jumps (counted in State.rejected)
        self.cameras_missed = 0  # own Camera seq numbers never received (lost upstream or on the bus)

    # zenoh thread
    def on_camera(self, msg: Camera, key: str) -> None:
        if msg.agent != self.i:
            return
        clock = self.clock
        if clock.seen and msg.t_sim > self.t_received() + clock.JUMP_S:
            self.time_jumps += 1  # an exposure far ahead of the sim clock: dropped, not adopted as "now"
            return
        with self.lock:
            last = self.camera
            if last is not None and msg.seq > last.seq + 1:
                self.cameras_missed += msg.seq - last.seq - 1
            self.camera = msg
            self.cam_recv_mono = time.monotonic()
            self.pacer.anchor(msg.t_sim if clock.seen else self.cam_recv_mono)
        self.wake()

    # the agent's thread (bus drains)
    def on_range(self, msg: Range, key: str) -> None:
        if msg.agent == self.i:
            with self.lock:
                self.rng = msg

    def on_share(self, share: "ShareDigest", key: str) -> None:
        entry = share.entry(self.i)  # reduced here, off the tick's latency path
        if entry is not None:
            with self.lock:
                self.shares[share.j] = entry

    def on_peer_state(self, msg: State, key: str) -> None:
        if keys.agent_from_key(key) == msg.agent and msg.agent != self.i:
            self.peer_states[msg.agent] = (int(msg.flags), time.monotonic())

    def on_clock(self, msg: Clock, key: str) -> None:
        clock = self.clock
        mono = time.monotonic()
        verdict = clock.check(msg.t_sim, mono)
        if verdict == JUMP:
            self.time_jumps += 1
            if self.time_jumps in (1, 10, 100, 1000):
                self.event(EventCode.GENERIC, f"clock jump to t_sim={msg.t_sim:.6g} s dropped "
                           f"(expected about {clock.expected(mono):.6g} s; {self.time_jumps} so far)", Level.WARNING)
            return
        if verdict == ADOPTED:
            self.event(EventCode.GENERIC, f"sim clock jumped {clock.gate.last_jump[0]:.6g} -> "
                       f"{msg.t_sim:.6g} s (confirmed by {clock.gate.confirm} Clocks)", Level.WARNING)
        with self.lock:
            clock.adopt(msg.t_sim, msg.speedup, msg.t_wall, time.monotonic(), time.time())

    # ------------------------------------------------------------------ queries
    def t_received(self) -> float:
        """The newest sim time this agent has *received* (Clock or camera stamp): staleness is
        judged against it, not against the extrapolated sim time, so a process that was not
        scheduled for a while does not call its queued-but-fresh data stale."""
        cam = self.camera
        return max(self.clock.t_clock, cam.t_sim if cam is not None else -math.inf)

    def stale(self) -> bool:
        """Own camera older than stale_after (sim s), or the sim clock stalled for 1 s (wall);
        a pure head (it measures nobody) is judged by its neighbours' shares."""
        cam = self.camera
        clock = self.clock
        if len(self.core.tab.share_ids) == 0:
            newest = max((s.t_meas for s in self.shares.values()), default=-math.inf) if self.shares else -math.inf
            return clock.seen and self.t_received() - newest > self.share_stale_after
        if cam is None:
            return True
        if clock.seen:
            if clock.quiet_s(time.monotonic()) > 1.0:
                return True  # the sim clock stalled (SITL paused or gone)
            return self.t_received() - cam.t_sim > self.stale_after
        return time.monotonic() - self.cam_recv_mono > self.stale_after  # no sim clock (field): wall time

    def fresh_shares(self, t_now: float) -> dict[int, ShareEntry]:
        return {j: s for j, s in self.shares.items() if t_now - s.t_meas <= self.share_stale_after}
