"""The per-vehicle controller process: bus measurements -> per-agent law -> limits -> MAVLink.

Two layers:
- `AgentCore` (pure, no I/O): agent i's edge tables from the scenario and `tick(...)`, which
  maps the bus messages it holds (its own Camera and Range, its in-neighbours' Shares) onto
  `controllers.agent_law.AgentInputs`, runs the law and the limits, and returns the setpoint.
  In rigid-body mode the law's (v_body, w_body) becomes v_ned = R_i v_body plus body rates; in
  multirotor mode the inputs are de-rotated into the level frames (R^3 x S^1) and the result is
  v_ned = Rz(psi_i) v_level plus the earth-frame yaw rate. R_i is the attitude the bearings
  were measured in: the camera's exposure attitude when the Camera carries it (docs/bus.md),
  else the autopilot's newest ATTITUDE_QUATERNION.
- `Agent` (I/O): a zenoh session (swarm_bridge.bus), a MAVLink link (swarm_bridge.mavlink_link)
  and the lifecycle: heartbeat, telemetry rates, fresh measurements, hold setpoints streamed
  before OFFBOARD/GUIDED, arm, mode/arm confirmed from HEARTBEAT, then the control loop.

Pacing (see `Agent._due`): control slots of 1/rate_hz in sim time (the bus Clock, 10 Hz in a rehearsal,
extrapolated in between at its speedup), centred on the camera's sampling grid, at most one
tick per slot. A fresh camera message ticks at once
(latency); a slot that saw none is filled by a clock tick when the next slot begins. So the
loop runs at exactly rate_hz per sim second with a 30 Hz or a 50 Hz camera. Without a sim clock
on the bus (the field) the same slots run on the wall clock. The MAVLink socket is drained at
every tick (and every 0.1 s), not on each telemetry datagram.

Safety (each raises a State flag and an Event on transitions): stale measurements (own camera
older than stale_after_s in sim time, or the sim clock stalled for 1 s of wall time) -> hold;
vehicle HEARTBEAT silent for heartbeat_timeout_s (wall) -> hold, report, exit code 3; range to
a neighbour below min_separation_m (measured ranges only) -> no closing velocity; geofence box;
speed and rate limits. If the vehicle leaves OFFBOARD right after a pause of our own setpoint
stream (this process starved), the mode is requested again once setpoints flow (max 5 times);
any other mode change (a pilot, a GCS) is only reported.

Bus rates: a Share on a new camera message at most at [control] share_rate_hz; a State at
[control] state_rate_hz and on every change of its flags.
"""

from __future__ import annotations

import gc
import math
import os
import select
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from controllers import so3
from controllers.agent_law import AgentInputs, agent_velocity, agent_velocity_r3s1, level_inputs
from controllers.laws import level_bearing_targets
from controllers.scenario import Scenario

from . import setpoint_messages as spm
from . import setpoints as sp
from .bus import keys
from .bus.timegate import ADOPTED, JUMP, TimeGate
from .bus.schema import (
    EDGE_BEARING, EDGE_DISTANCE, MODE_MULTIROTOR, MODE_RIGID_BODY, STATE_ARMED, STATE_HEARTBEAT_LOST,
    STATE_FLIGHT_FAILED, STATE_OFFBOARD, STATE_STALE, STATE_STOPPING, Camera, Clock, Event, EventCode, Level, Range, Share, State,
)

__all__ = ["MODES", "AgentTables", "AgentCore", "TickResult", "AgentOptions", "Agent", "HeartbeatLost"]

MODES = ("rigid-body", "multirotor")
EXIT_OK, EXIT_FAILED, EXIT_HEARTBEAT_LOST = 0, 1, 3


# ====================================================================== pure core

@dataclass(frozen=True)
class AgentTables:
    """Agent i's edges and targets, from the scenario (every agent loads the same one).

    out_ids (a,) j of (i, j) in E_B; bstar_out (a, 3) b*_ij [body of i]; bstar_out_level (a, 3)
    [level frame of i]. dist_out_ids (c,), dstar_out (c,) m. in_ids (h,) j of (j, i) in E_B,
    bstar_in (h, 3) [body of j], bstar_in_level. dist_in_ids (g,), dstar_in (g,).
    Share entries (what i publishes): share_ids (s,) = out bearing ids then distance-only ids,
    share_flags (s,), share_bstar (s, 3) unit target direction [body of i], share_dstar (s,) (NaN
    unless a distance edge). neighbours: every j whose Share i needs.
    """

    i: int
    n: int
    out_ids: np.ndarray
    bstar_out: np.ndarray
    bstar_out_level: np.ndarray
    dist_out_ids: np.ndarray
    dstar_out: np.ndarray
    in_ids: np.ndarray
    bstar_in: np.ndarray
    bstar_in_level: np.ndarray
    dist_in_ids: np.ndarray
    dstar_in: np.ndarray
    share_ids: np.ndarray
    share_flags: np.ndarray
    share_bstar: np.ndarray
    share_dstar: np.ndarray
    neighbours: tuple[int, ...]

    @classmethod
    def from_scenario(cls, sc: Scenario, i: int) -> "AgentTables":
        be, de = sc.bearing_edges.astype(np.intp), sc.distance_edges.astype(np.intp).reshape(-1, 2)
        bt = sc.bearing_targets
        yaw_t = so3.matrix_to_euler_zyx(sc.R_target)[2]
        bt_level = level_bearing_targets(sc.p_target, yaw_t, be)
        dt = sc.distance_targets
        out, inn = be[:, 0] == i, be[:, 1] == i
        dout, din = de[:, 0] == i, de[:, 1] == i
        out_ids = be[out, 1]
        dist_out_ids = de[dout, 1]
        extra = np.array([j for j in dist_out_ids if j not in set(out_ids.tolist())], dtype=np.intp)
        share_ids = np.concatenate([out_ids, extra]).astype(np.intp)
        flags = np.where(np.isin(share_ids, out_ids), EDGE_BEARING, 0) | np.where(np.isin(share_ids, dist_out_ids), EDGE_DISTANCE, 0)
        u = sc.p_target[i] - sc.p_target[share_ids]
        share_bstar = (u / np.linalg.norm(u, axis=1, keepdims=True)) @ sc.R_target[i]  # R*_i^T u / |u|
        share_dstar = np.full(len(share_ids), np.nan)
        if len(dist_out_ids):
            pos = {int(j): k for k, j in enumerate(share_ids)}
            share_dstar[[pos[int(j)] for j in dist_out_ids]] = dt[dout]
        neighbours = tuple(sorted(set(be[inn, 0].tolist()) | set(de[din, 0].tolist())))
        return cls(i=int(i), n=sc.n, out_ids=out_ids, bstar_out=bt[out], bstar_out_level=bt_level[out],
                   dist_out_ids=dist_out_ids, dstar_out=dt[dout], in_ids=be[inn, 0], bstar_in=bt[inn],
                   bstar_in_level=bt_level[inn], dist_in_ids=de[din, 0], dstar_in=dt[din], share_ids=share_ids,
                   share_flags=flags.astype(np.int64), share_bstar=share_bstar, share_dstar=share_dstar,
                   neighbours=neighbours)


@dataclass
class TickResult:
    """One tick: the setpoint and what produced it (for State, tests and events)."""

    setpoint: sp.Setpoint
    inputs: AgentInputs | None
    v_body_cmd: np.ndarray  # law after limits, body FRD of i (NaN when held without attitude)
    w_body_cmd: np.ndarray
    max_bearing_error: float
    dropped: int  # expected measurements missing this tick
    hold_reason: str = ""  # "" | "stale" | "no attitude" | ...


def _lookup(n: int, ids: np.ndarray) -> np.ndarray:
    """idx[j] = position of j in ids, -1 if absent. (n,) int."""
    idx = np.full(n, -1, dtype=np.intp)
    ok = (ids >= 0) & (ids < n)
    idx[ids[ok]] = np.flatnonzero(ok)
    return idx


_NAN3 = np.full(3, np.nan)
_EMPTY_DIR = np.zeros((0, 3))
_EMPTY_R = np.zeros(0)


def quat_to_matrix(q) -> np.ndarray:
    """Unit quaternion w, x, y, z (body -> NED, normalized here) -> R (3, 3). Scalar fast path of
    controllers.so3.quat_wxyz_to_matrix (same formulas) for one quaternion per message."""
    w, x, y, z = (float(c) for c in q)
    s = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w * s, x * s, y * s, z * s
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@dataclass(frozen=True)
class ShareEntry:
    """Neighbour j's Share reduced to its edge toward i: R_j (3, 3) body -> NED, b = b_ji
    [body of j], r = r_ji (NaN: none), flags EDGE_BEARING | EDGE_DISTANCE, t_meas sim s."""

    j: int
    t_meas: float
    R_j: np.ndarray
    b: np.ndarray
    r: float
    flags: int


class AgentCore:
    """Agent i's per-tick computation, no I/O. `tick(...)` is what the control loop calls."""

    def __init__(self, sc: Scenario, i: int, mode: str = "rigid-body", law: str | None = None,
                 max_speed: float | None = None, max_rate: float | None = None,
                 min_separation_m: float | None = None, geofence: bool = True) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r}: one of {', '.join(MODES)}")
        self.sc = sc
        self.i = int(i)
        self.mode = mode
        self.law = law or sc.control.law
        self.k_bearing = sc.control.k_bearing
        self.k_distance = sc.control.k_distance
        self.max_speed = sc.control.max_speed if max_speed is None else max_speed
        self.max_rate = sc.control.max_rate if max_rate is None else max_rate
        self.min_separation_m = sc.safety.min_separation_m if min_separation_m is None else min_separation_m
        self.box_min = sc.safety.geofence_min if geofence else None
        self.box_max = sc.safety.geofence_max if geofence else None
        self.tab = AgentTables.from_scenario(sc, i)
        self.needs_range = self.law != "bearing_only"  # 1/r in gradient and paper_literal
        self._cam_cache = None  # (camera message, cidx, b_body) of the last message seen
        self._rng_cache = None  # (range message, r_of)
        self._own_cache = None  # (camera, range, out-edge arrays)
        self._in_cache = None  # (share entries, in-edge arrays)
        self._parts = (None, None)  # the (own, in) edge arrays of the last build_inputs
        self._law_cache = None  # (own, in, R_i, law output, max bearing error) of the last law run
        self.out_of_formation: frozenset[int] = frozenset()  # peers a flight goes on without (swarm_bridge.flight)

    # ------------------------------------------------------------------ inputs
    def share_entry(self, share: Share) -> "ShareEntry | None":
        """What agent i needs from neighbour j's Share, extracted once per message (the
        agent's zenoh callback does this, off the latency path). None if j says nothing of i."""
        try:
            k = share.ids.tolist().index(self.i)
        except ValueError:
            return None
        return ShareEntry(j=int(share.agent), t_meas=float(share.t_meas), R_j=quat_to_matrix(share.q_ned_body),
                          b=share.b_body[k].copy(), r=float(share.r_m[k]), flags=int(share.flags[k]))

    def build_inputs(self, R_i: np.ndarray, camera: Camera | None, rng: Range | None,
                     shares: dict) -> tuple[AgentInputs, int, np.ndarray, np.ndarray]:
        """Map bus messages onto AgentInputs (full attitude, body frames).

        shares: j -> Share (or its `share_entry`). Missing measurements drop their edge
        (counted). -> (inputs, dropped, dir_ned (k,3) unit vectors toward neighbours with a
        known range, r (k,)) for min-separation. The edge tables of the own measurements and of
        the shares are rebuilt only when those messages change (a fill tick reuses both).
        """
        own = self._own_part(camera, rng)
        ent = self._entries(shares)
        inn = self._in_part(ent)
        self._parts = (own, inn)
        (out_ids, b_out, r_out, bstar_out, dout_ids, b_dout, r_dout, dstar_out, dropped_own,
         have, near_b, near_r) = own
        (in_ids, b_in, r_in, bstar_in, R_in, din_ids, b_din, r_din, dstar_in, R_din, dropped_in,
         hi, near_in_ned, near_in_r) = inn
        inputs = AgentInputs(self.i, R_i, out_ids, b_out, r_out, bstar_out, dout_ids, b_dout, r_dout, dstar_out,
                             in_ids, b_in, r_in, bstar_in, R_in, din_ids, b_din, r_din, dstar_in, R_din)
        self._level_masks = (have, hi)
        # min-separation: own ranges (direction -R_i b_ij toward j) and ranges shared by heads
        if len(near_r) or len(near_in_r):
            dir_ned = np.concatenate([-(near_b @ R_i.T), near_in_ned])
            r_sep = np.concatenate([near_r, near_in_r])
        else:
            dir_ned, r_sep = _EMPTY_DIR, _EMPTY_R
        return inputs, dropped_own + dropped_in, dir_ned, r_sep

    def _entries(self, shares: dict) -> tuple:
        """The neighbours' share entries about i, in neighbour order (None: missing)."""
        out = []
        for j in self.tab.neighbours:
            e = shares.get(j) if j not in self.out_of_formation else None
            if e is not None and not isinstance(e, ShareEntry):
                e = self.share_entry(e)
            out.append(e)
        return tuple(out)

    def _own_part(self, camera: Camera | None, rng: Range | None) -> tuple:
        """Out-edge arrays from i's own Camera and Range, cached per message pair."""
        c = self._own_cache
        if c is not None and c[0] is camera and c[1] is rng:
            return c[2]
        tab, n = self.tab, self.tab.n
        cidx, cam_b = self._camera_index(camera)
        r_of = self._range_of(rng)
        pc = cidx[tab.out_ids]
        have = pc >= 0
        b_out = cam_b[np.maximum(pc, 0)]
        r_out = r_of[tab.out_ids]
        if self.needs_range:
            have &= ~np.isnan(r_out)
        pd = cidx[tab.dist_out_ids]
        hd = (pd >= 0) & ~np.isnan(r_of[tab.dist_out_ids])
        dropped = int(len(have) - np.count_nonzero(have) + len(hd) - np.count_nonzero(hd))
        near = np.flatnonzero((r_of[:n] < self.min_separation_m) & (cidx >= 0))
        out = (tab.out_ids[have], b_out[have], r_out[have], tab.bstar_out[have],
               tab.dist_out_ids[hd], cam_b[pd[hd]], r_of[tab.dist_out_ids[hd]], tab.dstar_out[hd],
               dropped, have, cam_b[cidx[near]], r_of[near])
        self._own_cache = (camera, rng, out)
        return out

    def _in_part(self, ent: tuple) -> tuple:
        """In-edge arrays from the neighbours' share entries, cached while the entries are the
        same objects (the cache holds them, so identity cannot be reused)."""
        c = self._in_cache
        if c is not None and len(c[0]) == len(ent) and all(a is b for a, b in zip(c[0], ent)):
            return c[1]
        tab = self.tab
        got = [e for e in ent if e is not None]
        by_bear = {e.j: e for e in got if e.flags & EDGE_BEARING and (not self.needs_range or e.r == e.r)}
        by_dist = {e.j: e for e in got if e.flags & EDGE_DISTANCE and e.r == e.r}
        hi = np.array([int(j) in by_bear for j in tab.in_ids], dtype=bool)
        hdi = np.array([int(j) in by_dist for j in tab.dist_in_ids], dtype=bool)
        dropped = int(len(hi) - np.count_nonzero(hi) + len(hdi) - np.count_nonzero(hdi))
        eb = [by_bear[int(j)] for j in tab.in_ids[hi]]
        ed = [by_dist[int(j)] for j in tab.dist_in_ids[hdi]]
        es = [e for e in got if e.r < self.min_separation_m]
        out = (tab.in_ids[hi], np.array([e.b for e in eb]).reshape(-1, 3), np.array([e.r for e in eb]),
               tab.bstar_in[hi], np.array([e.R_j for e in eb]).reshape(-1, 3, 3),
               tab.dist_in_ids[hdi], np.array([e.b for e in ed]).reshape(-1, 3), np.array([e.r for e in ed]),
               tab.dstar_in[hdi], np.array([e.R_j for e in ed]).reshape(-1, 3, 3),
               dropped, hi, np.array([e.R_j @ e.b for e in es]).reshape(-1, 3),  # R_j b_ji: i -> j
               np.array([e.r for e in es]))
        self._in_cache = (ent, out)
        return out
    # ------------------------------------------------------------------ the tick
    def tick(self, R_i: np.ndarray | None, p_ned, camera: Camera | None, rng: Range | None,
             shares: dict[int, Share], stale: bool = False) -> TickResult:
        """One control step. R_i (3, 3) body FRD -> NED from the autopilot (None: unknown yet),
        p_ned (3,) or None. Held (zero setpoint) when stale or without attitude."""
        if R_i is None or stale:
            reason = "no attitude" if R_i is None else "stale"
            flags = sp.FLAG_HOLD | (sp.FLAG_STALE if stale else 0)
            return TickResult(sp.hold_setpoint(self.mode, flags), None, np.zeros(3), np.zeros(3), math.nan, 0, reason)
        R_i = np.asarray(R_i, dtype=float)
        inputs, dropped, dir_ned, r_sep = self.build_inputs(R_i, camera, rng, shares)
        lim = dict(p_ned=p_ned, dir_ned=dir_ned, r=r_sep, min_separation_m=self.min_separation_m,
                   box_min=self.box_min, box_max=self.box_max)
        # the law's output depends only on the messages and R_i: a fill tick (same camera, range,
        # shares and exposure attitude, all treated as immutable) reuses it; limits run every tick
        own, inn = self._parts
        c = self._law_cache
        if c is not None and c[0] is own and c[1] is inn and c[2] is R_i:
            law_out, err = c[3], c[4]
        else:
            if self.mode == "rigid-body":
                law_out = agent_velocity(inputs, self.law, self.k_bearing, self.k_distance)
                err_b, err_t = inputs.b_out, inputs.bstar_out
            else:
                have, hi = self._level_masks
                lev = level_inputs(inputs, self.tab.bstar_out_level[have], self.tab.bstar_in_level[hi])
                law_out = agent_velocity_r3s1(lev, self.law, self.k_bearing, self.k_distance)
                err_b, err_t = lev.b_out, lev.bstar_out
            err = float(np.sqrt(np.max(np.sum((err_b - err_t) ** 2, axis=1)))) if len(err_b) else math.nan
            self._law_cache = (own, inn, R_i, law_out, err)
        if self.mode == "rigid-body":
            v_body, w_body = law_out
            setp = sp.rigid_body_setpoint(R_i, v_body, w_body, self.max_speed, self.max_rate, **lim)
            w_cmd = setp.w_body
        else:
            v_level, yaw_rate = law_out
            psi = math.atan2(R_i[1, 0], R_i[0, 0])
            setp = sp.multirotor_setpoint(psi, v_level, yaw_rate, self.max_speed, self.max_rate, **lim)
            w_cmd = R_i[2] * setp.yaw_rate  # R_i^T e3 psi_dot: body rates of a pure yaw motion
        return TickResult(setp, inputs, R_i.T @ setp.v_ned, w_cmd, err, dropped)

    def _camera_index(self, camera: Camera | None) -> tuple[np.ndarray, np.ndarray]:
        """(cidx (n,): row of j in camera.b_body or -1, b_body), computed once per message."""
        c = self._cam_cache
        if c is not None and c[0] is camera:
            return c[1], c[2]
        if camera is not None and len(camera.ids):
            out = (_lookup(self.tab.n, camera.ids), camera.b_body)
            if self.out_of_formation:  # a failed peer is no neighbour any more: its edges drop
                out[0][list(self.out_of_formation)] = -1
        else:
            out = (np.full(self.tab.n, -1, np.intp), np.zeros((1, 3)))
        self._cam_cache = (camera, *out)
        return out

    def _range_of(self, rng: Range | None) -> np.ndarray:
        """r_of (n + 1,): own range to j, NaN if none (r_of[n] stays NaN); once per message."""
        c = self._rng_cache
        if c is not None and c[0] is rng:
            return c[1]
        n = self.tab.n
        r_of = np.full(n + 1, np.nan)
        if rng is not None and len(rng.ids):
            ok = (rng.ids >= 0) & (rng.ids < n)
            r_of[rng.ids[ok]] = rng.r_m[ok]
        self._rng_cache = (rng, r_of)
        return r_of

    def share_message(self, seq: int, t_sim: float, q_ned_body, camera: Camera | None, rng: Range | None) -> Share | None:
        """What i shares: its attitude and its latest measurement of each out-edge neighbour."""
        tab = self.tab
        if camera is None or q_ned_body is None:
            return None
        cidx, _ = self._camera_index(camera)
        pc = cidx[tab.share_ids]
        have = pc >= 0
        r = self._range_of(rng)[tab.share_ids]
        return Share(agent=self.i, seq=seq, t_sim=t_sim, t_meas=camera.t_sim, q_ned_body=np.asarray(q_ned_body, float),
                     ids=tab.share_ids[have], flags=tab.share_flags[have], b_body=camera.b_body[pc[have]],
                     r_m=r[have], bstar_body=tab.share_bstar[have], dstar_m=tab.share_dstar[have])


# ====================================================================== the process

class HeartbeatLost(Exception):
    pass


class _Stopped(Exception):
    pass


@dataclass
class AgentOptions:
    """Everything `swarm-bridge agent` takes (see swarm_bridge.commands.agent)."""

    scenario: Scenario
    agent_id: int
    mavlink_url: str
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    run_id: str = "default"
    mode: str = "rigid-body"
    law: str | None = None
    arm: bool = False
    signing_key: bytes | None = None  # the fleet secret; the link signs with derive_key(secret, agent_id + 1)
    link_signing_key: bytes | None = None  # or the link's own key, already derived (overrides signing_key)
    heartbeat_timeout_s: float = 4.0
    connect_timeout_s: float = 30.0
    stale_after_s: float | None = None
    hold_before_mode_s: float = 1.0
    hold_min_messages: int = 10
    reengage: bool = True  # re-request the mode after a failsafe caused by our own setpoint gap
    flight: bool | None = None  # a whole flight (swarm_bridge.flight); None: the scenario's [mission] takeoff
    origin: object = None  # controllers.geodesy.Geodetic: the shared NED origin of a flight (None: own home)
    px4_position_setpoints: bool = True  # PX4 flights: integrated position + velocity feed-forward (setpoints.py)


class Agent:
    """One vehicle's controller. `with Agent(opts) as a: code = a.run()`; `request_stop()` (signal
    handlers) ends `run()` through the same path as a normal stop: hold setpoints, close."""

    def __init__(self, opts: AgentOptions) -> None:
        self.opts = opts
        sc = opts.scenario
        if not 0 <= opts.agent_id < sc.n:
            from .errors import UserError
            raise UserError(f"--id {opts.agent_id}: scenario {sc.name} has agents 0..{sc.n - 1}")
        self.i = opts.agent_id
        self.core = AgentCore(sc, self.i, opts.mode, opts.law)
        self.period = 1.0 / sc.control.rate_hz
        self.stale_after = (opts.stale_after_s or sc.safety.stale_after_s
                            or (5.0 / sc.sensors.rate_hz + sc.sensors.latency_s))
        # bus rates (sim time): a Share at most every share_period (on a new camera message, with
        # half a camera period of slack: a 30 Hz camera gives exactly every 2nd one at 15 Hz), a
        # State every state_period (and on every change of flags: the monitor counts failsafes
        # on their edges)
        cam_period = 1.0 / sc.sensors.rate_hz
        self.share_period = max(0.0, 1.0 / sc.control.share_rate_hz - 0.5 * cam_period)
        # synchronized shutters put every agent's camera tick on the cores at once: yield after the
        # send so the others' setpoints go first. Free-running cameras (the default, and real ones)
        # do not queue, and the extra cache-cold wake-up would cost ~6 % of an agent's CPU
        self.post_send_yield_s = 0.0 if sc.sensors.stagger else self.POST_SEND_YIELD_S
        self.state_period = max(0.0, 1.0 / sc.control.state_rate_hz - 0.5 * self.period)
        # a neighbour's Share is fresh for 3 of its periods (or the measurement staleness if longer)
        self.share_stale_after = max(self.stale_after, 3.0 / min(sc.control.share_rate_hz, sc.sensors.rate_hz)
                                     + sc.sensors.latency_s)
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._lock = threading.Lock()
        self.session = None
        self.link = None
        self._subs: list = []
        self._pubs: dict = {}
        self._reliable = None  # ReliableSender of the Events (start() makes it)
        self._token = None
        # latest bus data (written by zenoh callbacks under _lock)
        self.camera: Camera | None = None
        self.rng: Range | None = None
        self.shares: dict[int, ShareEntry] = {}
        self.t_clock = -math.inf  # latest sim time from Clock
        self._clock_gate = TimeGate(self.CLOCK_JUMP_S, confirm=3, sources=False)
        self.time_jumps = 0  # Clocks / camera stamps dropped as time jumps (counted in State.rejected)
        self.t_clock_wall = -math.inf  # monotonic receipt of it
        self._t_sim_hi = -math.inf  # the largest sim time now_sim() returned (it never goes back)
        self._clock_period = 0.1  # sim s between Clocks (measured from them)
        self.clock_seen = False
        self.speedup = 1.0  # sim s per wall s, from the Clock
        self._t_ref: float | None = None  # slot grid origin: the first camera's t_sim (or receipt time)
        self._last_slot = -(1 << 62)  # the last control slot that ticked
        self._owed_fill = False
        self._mono_polled = -math.inf
        self._pull: list = []  # (pull BusSubscriber, handler)
        self._pull_clock: list = []
        self._t_last_send = math.inf
        self._mono_last_send = math.inf
        self._mono_gap = -math.inf
        self._gap_len = 0.0
        self._mono_dropped: float | None = None  # when the vehicle left OFFBOARD/GUIDED after our gap
        self.reengaged = 0
        # counters / state
        self.seq_state = 0
        self.seq_share = 0
        self.setpoints_sent = 0
        self.stale_ticks = 0
        self.dropped = 0
        self.flags = 0
        self.latencies: deque = deque(maxlen=100000)
        self._used_cam_seq = -1
        self._exposure_cache = None  # (camera message, R_i at its exposure)
        self._shared_cam_seq = -1
        self._t_share_cam = -math.inf  # camera stamp of the last Share published
        self._t_state = -math.inf  # sim time of the last State published, and its flags
        self._state_flags = -1
        self._latency_unreported = math.nan
        self._last_tick_mono = -math.inf
        self._cam_recv_mono = -math.inf
        self._active: dict[str, bool] = {}
        self.exit_code = EXIT_OK
        self.ready = False
        # a whole flight (swarm_bridge.flight): its phase/airborne flags, the offset of this vehicle's
        # local frame in the shared one, and every other agent's newest State flags (the quorum)
        self.flying = sc.mission.takeoff if opts.flight is None else bool(opts.flight)
        self.flight = None
        self.flight_plan = None
        if self.flying:
            from .errors import UserError
            from .flight import FlightPlan
            try:
                self.flight_plan = FlightPlan.from_scenario(sc, self.i)
            except ValueError as e:
                raise UserError(str(e)) from None
        self.flight_flags = 0
        self.p_offset_ned = np.zeros(3)
        self.position_target: sp.PositionIntegrator | None = None  # PX4 flights: set by swarm_bridge.flight
        self.peer_states: dict[int, tuple[int, float]] = {}

    # ------------------------------------------------------------------ context
    def __enter__(self) -> "Agent":
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request_stop(self) -> None:
        """Async-signal-safe enough: sets a flag and writes one byte to the wake pipe."""
        self._stop.set()
        self._wake()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass

    # ------------------------------------------------------------------ bus
    def start(self) -> None:
        from .bus.offloop import ReliableSender, stream_publisher
        from .bus.session import BusSubscriber, declare_publisher, declare_token, open_session
        from .mavlink_link import VehicleLink
        from .mavlink_signing import derive_key

        o = self.opts
        run, i, n = o.run_id, self.i, o.scenario.n
        keys.check_run_id(run)
        link_key = o.link_signing_key
        if link_key is None and o.signing_key is not None:
            link_key = derive_key(o.signing_key, i + 1)  # vehicle i is system i + 1
        self.link = VehicleLink(o.mavlink_url, source_system=i + 1, signing_key=link_key,
                                flight=self.flying)  # bad URL: fail first
        mode = "client" if o.zenoh_connect and o.zenoh_config is None else None
        self.session = open_session(mode=mode, connect=o.zenoh_connect, config_file=o.zenoh_config,
                                    connect_timeout_s=10.0 if mode == "client" else None)
        # Share and State are streaming (DROP: a partitioned or stalled link never holds the
        # control loop, a newer one supersedes); Events are reliable, put off the loop
        self._pubs = {"share": stream_publisher(self.session, keys.share(run, i)),
                      "state": stream_publisher(self.session, keys.state(run, i)),
                      "event": declare_publisher(self.session, keys.event(run, i))}
        self._reliable = ReliableSender(f"agent{i}-events")
        # Only the camera, which starts a tick, runs a callback in zenoh's receiving thread (direct:
        # decode, copy, wake). Range, Clock and the neighbours' Shares wait in zenoh's queues and
        # are decoded on this thread after each tick's send (`_drain_bus`): no GIL hand-off per
        # message, and none of that work on the measurement -> setpoint path.
        self._subs = [
            BusSubscriber(self.session, keys.camera(run, i), self._on_camera, expect=Camera, n=n, direct=True),
        ]
        self._pull_clock = [(BusSubscriber(self.session, keys.clock(run), expect=Clock, n=n, pull=True), self._on_clock)]
        self._pull = self._pull_clock + [
            (BusSubscriber(self.session, keys.range_(run, i), expect=Range, n=n, pull=True), self._on_range),
        ] + [(BusSubscriber(self.session, keys.share(run, j), expect=Share, n=n, pull=True), self._on_share)
             for j in self.core.tab.neighbours]
        if self.flying:
            self._pull += [(BusSubscriber(self.session, keys.state(run, j), expect=State, n=n, pull=True), self._on_peer_state)
                           for j in range(n) if j != i]
        self._subs += [sub for sub, _ in self._pull]
        self._token = declare_token(self.session, keys.alive_agent(run, i))
        self.event(EventCode.STARTED, f"agent {i} started ({o.mode}, law {self.core.law}, {o.mavlink_url})")

    @property
    def rejected(self) -> int:
        return sum(s.rejected for s in self._subs) + self.time_jumps

    def _drain_bus(self, clock_only: bool = False) -> None:
        """Decode what the pull subscribers queued (every payload validated, rejects counted) and
        hand each valid message, oldest first, to its handler. clock_only: just the Clock (what
        the waits between ticks need to pace the slots; each poll of an empty queue costs ~20 us
        on a loaded machine, and the control loop drains everything once per tick anyway)."""
        for sub, handler in (self._pull_clock if clock_only else self._pull):
            for msg, key in sub.poll():
                handler(msg, key)

    # zenoh thread (camera only): copy and wake; the other handlers run in _drain_bus
    def _on_camera(self, msg: Camera, key: str) -> None:
        if msg.agent != self.i:
            return
        if self.clock_seen and msg.t_sim > self.t_received() + self.CLOCK_JUMP_S:
            self.time_jumps += 1  # an exposure far ahead of the sim clock: dropped, not adopted as "now"
            return
        with self._lock:
            self.camera = msg
            self._cam_recv_mono = time.monotonic()
            if self._t_ref is None:
                self._t_ref = msg.t_sim if self.clock_seen else self._cam_recv_mono
        self._wake()

    def _on_range(self, msg: Range, key: str) -> None:
        if msg.agent == self.i:
            with self._lock:
                self.rng = msg

    def _on_share(self, msg: Share, key: str) -> None:
        if keys.agent_from_key(key) == msg.agent:
            entry = self.core.share_entry(msg)  # reduced here, off the tick's latency path
            if entry is not None:
                with self._lock:
                    self.shares[msg.agent] = entry

    def _on_peer_state(self, msg: State, key: str) -> None:
        if keys.agent_from_key(key) == msg.agent:
            self.peer_states[msg.agent] = (int(msg.flags), time.monotonic())

    def _on_clock(self, msg: Clock, key: str) -> None:
        # a Clock far ahead of where the last one and the wall clock put sim time is a jump: dropped
        # and counted, adopted only when the next Clocks confirm it (swarm_bridge.bus.timegate)
        expected = None
        if math.isfinite(self.t_clock):
            expected = self.t_clock + max(0.0, time.monotonic() - self.t_clock_wall) * self.speedup
        verdict = self._clock_gate.check(msg.t_sim, ref=expected)
        if verdict == JUMP:
            self.time_jumps += 1
            if self.time_jumps in (1, 10, 100, 1000):
                self.event(EventCode.GENERIC, f"clock jump to t_sim={msg.t_sim:.6g} s dropped "
                           f"(expected about {expected:.6g} s; {self.time_jumps} so far)", Level.WARNING)
            return
        if verdict == ADOPTED:
            self.event(EventCode.GENERIC, f"sim clock jumped {self._clock_gate.last_jump[0]:.6g} -> "
                       f"{msg.t_sim:.6g} s (confirmed by {self._clock_gate.confirm} Clocks)", Level.WARNING)
        with self._lock:
            if msg.t_sim > self.t_clock:
                if math.isfinite(self.t_clock) and msg.t_sim - self.t_clock < 1.0:
                    self._clock_period = msg.t_sim - self.t_clock  # the spacing the SITL publishes at
                self.t_clock = msg.t_sim
                # when it was published (it waited in the queue until this drain): the publisher's
                # stamp on the same machine, at most 0.1 s back
                waited = min(max(time.time() - msg.t_wall, 0.0), 0.1) if msg.t_wall > 0 else 0.0
                self.t_clock_wall = time.monotonic() - waited
            self.clock_seen = True
            if msg.speedup > 0 and math.isfinite(msg.speedup):
                self.speedup = msg.speedup

    def event(self, code: int, text: str, level: int = Level.INFO) -> None:
        t = self.t_clock if math.isfinite(self.t_clock) else math.nan
        pub = self._pubs.get("event")
        if pub is not None and self._reliable is not None:
            self._reliable.put(pub, Event(self.i, t, int(level), int(code), text, time.time()).encode())
        if level >= Level.WARNING:
            print(f"swarm-bridge agent {self.i}: {text}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ time
    # Clocks come at ~10 Hz (each one costs every agent a message); in between, sim time is
    # extrapolated at the Clock's speedup for at most 1.5 Clock periods (sim s): a SITL that
    # slips or stalls stops the estimate there, instead of it running ahead (the estimate never
    # goes back, so running ahead would pause the control slots until the SITL caught up)
    CLOCK_EXTRAPOLATE_PERIODS = 1.5
    # sim seconds a Clock (or a camera stamp) may lead the wall-clock extrapolation of the last
    # Clock before it counts as a jump: far above any SITL catch-up burst or scheduling stall
    CLOCK_JUMP_S = 5.0

    def now_sim(self) -> float:
        """Sim time: the last Clock extrapolated at its speedup (never decreasing, never behind
        the newest camera stamp); in the field, without a clock, the wall clock's monotonic s."""
        if self.clock_seen:
            cam = self.camera
            dt_sim = min((time.monotonic() - self.t_clock_wall) * self.speedup,
                         self.CLOCK_EXTRAPOLATE_PERIODS * self._clock_period)
            t = max(self.t_clock + dt_sim, cam.t_sim if cam is not None else -math.inf, self._t_sim_hi)
            self._t_sim_hi = t
            return t
        return time.monotonic()

    def t_received(self) -> float:
        """The newest sim time this process has *received* (Clock or camera stamp): staleness is
        judged against it, not against the extrapolated now_sim(), so a process that was not
        scheduled for a while does not call its queued-but-fresh data stale."""
        cam = self.camera
        return max(self.t_clock, cam.t_sim if cam is not None else -math.inf)

    def measurements_stale(self) -> bool:
        cam = self.camera
        tab = self.core.tab
        if len(tab.share_ids) == 0:  # a pure head: judge by its neighbours' shares
            newest = max((s.t_meas for s in self.shares.values()), default=-math.inf) if self.shares else -math.inf
            return self.clock_seen and self.t_received() - newest > self.share_stale_after
        if cam is None:
            return True
        if self.clock_seen:
            if time.monotonic() - self.t_clock_wall > 1.0:
                return True  # the sim clock stalled (SITL paused or gone)
            return self.t_received() - cam.t_sim > self.stale_after
        return time.monotonic() - self._cam_recv_mono > self.stale_after  # no sim clock (field): wall time

    def _fresh_shares(self, t_now: float) -> dict[int, ShareEntry]:
        return {j: s for j, s in self.shares.items() if t_now - s.t_meas <= self.share_stale_after}

    # ------------------------------------------------------------------ MAVLink helpers
    def _service(self, wait_s: float = 0.0, mavlink_wakes: bool = True, check_stop: bool = True) -> None:
        """Wait for MAVLink or a wake-up, drain both, keep our heartbeat, check for loss/stop.

        mavlink_wakes=False (the control loop): only the bus and timeouts wake us; the MAVLink
        socket is drained at every tick and at least every 0.1 s, which saves a wake-up per
        telemetry datagram (the kernel buffers them meanwhile)."""
        link = self.link
        fd = link.fileno() if mavlink_wakes else -1
        if fd == -1:
            fd = None
            wait_s = min(wait_s, 0.1)
        if wait_s > 0:
            rl = [self._wake_r] + ([fd] if fd is not None else [])
            try:
                select.select(rl, [], [], wait_s if fd is not None or not mavlink_wakes else min(wait_s, 0.005))
            except (InterruptedError, ValueError):
                pass
        try:
            os.read(self._wake_r, 4096)
        except (BlockingIOError, OSError):
            pass
        if mavlink_wakes or time.monotonic() - self._mono_polled >= 0.1:
            self._poll_link()
        # the Clocks move now_sim() on; in the control loop (mavlink_wakes False) the rest waits
        # for the drain after the next tick's send
        self._drain_bus(clock_only=not mavlink_wakes)
        link.heartbeat_due()
        if check_stop and self._stop.is_set():
            raise _Stopped()
        if link.tel.heartbeats and time.monotonic() - link.tel.t_heartbeat > self.opts.heartbeat_timeout_s:
            raise HeartbeatLost()

    def _poll_link(self) -> None:
        self.link.poll()
        self._mono_polled = time.monotonic()

    def _send(self, setp: sp.Setpoint) -> None:
        link = self.link
        pi = self.position_target
        if pi is not None and setp.yaw_rate is not None and link.tel.p_ned is not None:
            # PX4 in a flight: integrated position + velocity feed-forward (swarm_bridge.setpoints)
            mono = time.monotonic()
            dt = mono - self._mono_last_send if math.isfinite(self._mono_last_send) else 0.0
            p_sp = pi.step(setp.v_ned, link.tel.p_ned, dt * max(self.speedup, 1.0))
            link.send_batch([spm.position_velocity_target_message(link.time_boot_ms(), link.target_system,
                                                                  link.target_component, p_sp, setp.v_ned, setp.yaw_rate)])
        else:
            link.send_batch(spm.setpoint_messages(setp, link.time_boot_ms(), link.target_system, link.target_component,
                                                  link.autopilot or "px4"))
        self.setpoints_sent += 1
        mono = time.monotonic()
        t = self.now_sim() if self.clock_seen else mono
        gap = t - self._t_last_send  # in the autopilot's time base (sim time under a SITL)
        # a pause of this process (stopped, starved) also shows on the wall clock, scaled to the
        # autopilot's time base: the sim clock's own messages may still be queued behind it
        gap = max(gap, (mono - self._mono_last_send) * max(self.speedup, 1.0))
        if gap > self.GAP_S and math.isfinite(gap):
            self._mono_gap = mono  # our own stream paused long enough to trip an offboard timeout
            self._gap_len = gap
        self._t_last_send = t
        self._mono_last_send = mono

    def _send_hold(self) -> None:
        self._send(sp.hold_setpoint(self.opts.mode))

    def _p_ned(self):
        """Position in the shared NED frame: the autopilot's local one plus the flight's offset."""
        p = self.link.tel.p_ned if self.link is not None else None
        if p is None or not self.flying:
            return p
        return (p[0] + self.p_offset_ned[0], p[1] + self.p_offset_ned[1], p[2] + self.p_offset_ned[2])

    def _hold_gap(self) -> float:
        """Wall seconds between hold setpoints outside the control loop: 20 Hz in sim time (the
        autopilot's), whatever the speedup."""
        return 0.05 / max(self.speedup, 1.0)

    def _attitude(self) -> np.ndarray | None:
        q = self.link.tel.q_ned_body
        if q is None:
            return None
        qa = np.asarray(q, dtype=float)
        nrm = float(np.linalg.norm(qa))
        if not (math.isfinite(nrm) and nrm > 0.5):
            return None
        return quat_to_matrix(qa)

    def _exposure_attitude(self, cam: Camera | None) -> np.ndarray | None:
        """R_i the camera's bearings are expressed in: its attitude at the exposure when the
        Camera carries it, else the autopilot's newest (None until the autopilot reports one).

        Why it matters: a multirotor's tilt follows its commanded acceleration, so it jumps
        when a new setpoint lands; bearings de-rotated with an attitude from the other side
        of such a jump are off by the jump, which the next setpoint feeds back (the R^3 x S^1
        loop then drifts instead of converging)."""
        if cam is None or cam.q_ned_body is None or self.link.tel.q_ned_body is None:
            return self._attitude()
        c = self._exposure_cache
        if c is None or c[0] is not cam:
            c = self._exposure_cache = (cam, quat_to_matrix(cam.q_ned_body))
        return c[1]

    def _stream_hold(self, duration_s: float, min_msgs: int) -> None:
        t0 = time.monotonic()
        sent = 0
        gap = min(self._hold_gap(), duration_s / max(min_msgs, 1))
        while sent < min_msgs or time.monotonic() - t0 < duration_s:
            self._send(sp.hold_setpoint(self.opts.mode))
            self._publish_share()
            sent += 1
            t_next = time.monotonic() + gap
            while time.monotonic() < t_next:
                self._service(wait_s=max(0.0, t_next - time.monotonic()))

    def _command(self, fn, what: str) -> int:
        """Run a COMMAND_LONG while hold setpoints keep streaming (PX4 drops offboard otherwise)."""
        link = self.link
        t_hold = [time.monotonic()]

        def between():
            if time.monotonic() - t_hold[0] >= self._hold_gap():
                self._send(sp.hold_setpoint(self.opts.mode))
                t_hold[0] = time.monotonic()

        orig_poll = link.poll

        def poll(wait_s=0.0):
            n = orig_poll(wait_s)
            between()
            if self._stop.is_set():
                raise _Stopped()
            return n

        link.poll = poll
        try:
            return fn()
        finally:
            link.poll = orig_poll

    # ------------------------------------------------------------------ lifecycle
    def run(self) -> int:
        try:
            return self._lifecycle() or EXIT_OK
        except _Stopped:
            return EXIT_OK
        except HeartbeatLost:
            self.flags |= STATE_HEARTBEAT_LOST | sp.FLAG_HOLD | (STATE_FLIGHT_FAILED if self.flying else 0)
            self.event(EventCode.HEARTBEAT_LOST,
                       f"vehicle HEARTBEAT lost for > {self.opts.heartbeat_timeout_s:g} s: stopping", Level.ERROR)
            self._publish_state(None)
            self.exit_code = EXIT_HEARTBEAT_LOST
            return EXIT_HEARTBEAT_LOST
        except Exception as e:  # LinkError and friends: report on the bus, then the same teardown
            from .mavlink_link import LinkError
            if not isinstance(e, LinkError):
                raise
            self.event(EventCode.GENERIC, f"MAVLink: {e}", Level.ERROR)
            self.exit_code = EXIT_FAILED
            return EXIT_FAILED

    def _lifecycle(self) -> int | None:
        from .mavlink_link import LinkError, mavlink

        o, link = self.opts, self.link
        # 1. the vehicle's heartbeat
        autopilot = link.wait_heartbeat(o.connect_timeout_s, stop=self._stop.is_set)
        self.event(EventCode.GENERIC, f"vehicle sysid {link.target_system} autopilot {autopilot} mode {link.mode_name()}")
        # 2. telemetry rates (a refusal is reported, not fatal: the vehicle may stream anyway)
        rate = max(50.0, 1.0 / self.period)
        for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            try:
                res = link.request_message_interval(msg_id, rate)
                if res != mavlink.MAV_RESULT_ACCEPTED:
                    self.event(EventCode.GENERIC, f"SET_MESSAGE_INTERVAL {msg_id}: result {res}", Level.WARNING)
            except LinkError as e:
                self.event(EventCode.GENERIC, str(e), Level.WARNING)
            self._service()
        if self.flying:  # a whole flight: its phases run the rest (swarm_bridge.flight)
            from .flight import Flight

            self.flight = Flight(self, self.flight_plan, o.origin)
            return self.flight.run()
        # 3. fresh measurements (own camera + attitude; neighbours' shares, up to a grace period)
        t0 = time.monotonic()
        t_own = None
        while True:
            self._service(wait_s=0.05)
            self._publish_share()
            own_ok = self._attitude() is not None and not self.measurements_stale()
            if own_ok and t_own is None:
                t_own = time.monotonic()
            if own_ok:
                fresh = self._fresh_shares(self.t_received())
                if all(j in fresh for j in self.core.tab.neighbours) or time.monotonic() - t_own > 3.0:
                    break
            if time.monotonic() - t0 > o.connect_timeout_s and t_own is None:
                raise LinkError(f"no fresh measurements / attitude within {o.connect_timeout_s:g} s")
        # ArduCopter turns to face its travel direction when a velocity setpoint ignores yaw
        # (WP_YAW_BEHAVIOR != 0), overriding the rigid-body mode's #82 body rates: own the heading
        yaw_param = link.profile.yaw_behavior_param
        if yaw_param is not None and o.mode == "rigid-body":
            try:
                got = link.set_param(yaw_param, 0, mavlink.MAV_PARAM_TYPE_INT8)
                if got != 0:
                    self.event(EventCode.GENERIC, f"{yaw_param} stays {got:g}: the heading may follow travel",
                               Level.WARNING)
            except LinkError as e:
                self.event(EventCode.GENERIC, f"{e}: the heading may follow travel", Level.WARNING)
        # 4. hold setpoints before the mode switch, then OFFBOARD / GUIDED, then arm
        self._stream_hold(o.hold_before_mode_s, o.hold_min_messages)
        if not link.mode_is_offboard():
            for attempt in range(3):  # DENIED when a starved stream looked stale to the autopilot: retry
                res = self._command(link.request_offboard, "mode")
                if res == mavlink.MAV_RESULT_ACCEPTED:
                    break
                self._stream_hold(0.5, 5)
            else:
                raise LinkError(f"DO_SET_MODE refused (result {res})")
        if not self._confirm(link.mode_is_offboard):
            raise LinkError(f"mode not confirmed by HEARTBEAT (custom_mode {link.tel.custom_mode})")
        self.event(EventCode.MODE_CHANGE, f"mode {link.mode_name()} confirmed")
        if o.arm and not link.tel.armed:
            for attempt in range(3):
                res = self._command(link.arm, "arm")
                if res == mavlink.MAV_RESULT_ACCEPTED:
                    break
                self._stream_hold(0.5, 5)
            else:
                raise LinkError(f"arm refused (result {res})")
            if not self._confirm(lambda: link.tel.armed):
                raise LinkError("arming not confirmed by HEARTBEAT")
            self.event(EventCode.ARMED, "armed (confirmed by HEARTBEAT)")
        # 5. the control loop
        self._control_loop()

    def _confirm(self, pred, timeout_s: float = 5.0) -> bool:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.link.tel.t_heartbeat >= t0 - 1e-9 and pred():
                return True
            self._send(sp.hold_setpoint(self.opts.mode))
            t_next = time.monotonic() + self._hold_gap()
            while time.monotonic() < t_next:
                self._service(wait_s=max(0.0, t_next - time.monotonic()))
        return False

    POST_SEND_YIELD_S = 0.003  # after a camera tick's send, synchronized shutters only (wall s)
    GAP_S = 0.8  # a setpoint gap this long (autopilot time) can trip PX4 COM_OF_LOSS_T = 1 s
    REENGAGE_MAX = 5

    def _maybe_reengage(self) -> None:
        """The vehicle left OFFBOARD/GUIDED right after *our* setpoint stream paused (this process
        was starved): once setpoints have flowed again for 1 s, ask for the mode again. A mode
        change without such a gap (a pilot, a GCS) is respected and only reported."""
        link = self.link
        if self._mono_dropped is None or not self.opts.reengage:
            return
        if link.mode_is_offboard():
            self._mono_dropped = None
            return
        if time.monotonic() - max(self._mono_dropped, self._mono_gap) < 1.0 or self.reengaged >= self.REENGAGE_MAX:
            return
        from .mavlink_link import LinkError, mavlink

        self.reengaged += 1
        self._mono_dropped = None
        try:
            res = self._command(link.request_offboard, "mode")
        except LinkError as e:
            res = str(e)
        ok = res == mavlink.MAV_RESULT_ACCEPTED
        self.event(EventCode.MODE_CHANGE, f"re-engage {self.reengaged}/{self.REENGAGE_MAX}: mode request "
                   f"{'accepted' if ok else f'failed ({res})'}", Level.WARNING)

    def _control_loop(self) -> None:
        # everything allocated so far (imports, sessions, tables) leaves the GC's generations:
        # full collections stay short inside the loop (p99 latency)
        gc.collect()
        gc.freeze()
        while True:
            self._maybe_reengage()
            if self.flight is not None:
                self.flight.check()
            reason, slot = self._due()
            if reason:
                self._last_slot = slot
                self._tick()
                if not self.ready:
                    self.ready = True
                    print(f"swarm-bridge agent {self.i}: ready", flush=True)
                    self.event(EventCode.READY, "control loop running")
            self._service(wait_s=self._wait_time(), mavlink_wakes=False)

    # Pacing: control slots of one period on a grid centred on the camera's sampling times
    # (slot = round((t - t_ref) / period)). At most one tick per slot: a fresh camera message
    # ticks at once if its slot has not ticked yet; a slot that saw no camera is filled by a
    # clock tick when the next slot begins. So the loop runs at exactly rate_hz in sim time
    # whatever the camera rate, and a camera at the loop rate always triggers its own tick.
    def _slot(self, t: float) -> int:
        t_ref = self._t_ref if self._t_ref is not None else 0.0
        return math.floor((t - t_ref) / self.period + 0.5)

    def _slot_now(self) -> float:
        return self.now_sim() if self.clock_seen else time.monotonic()

    def _due(self) -> tuple[str, int]:
        s = self._slot(self._slot_now())
        cam = self.camera
        if cam is not None and cam.seq != self._used_cam_seq and s > self._last_slot and not self.measurements_stale():
            # slot s-1 went unticked (this process was late to see the clock): its tick follows
            # right after this one, so the rate holds while the camera keeps its latency
            self._owed_fill = s - 1 > self._last_slot
            return "camera", s
        if self._owed_fill:
            self._owed_fill = False
            return "fill", self._last_slot
        if s - 1 > self._last_slot:
            return "clock" if self.clock_seen else "wall", s - 1
        # the sim clock stalled (SITL paused or gone): keep hold setpoints flowing on the wall clock
        if (self.clock_seen and time.monotonic() - self.t_clock_wall > 0.5
                and time.monotonic() - self._last_tick_mono >= self.period):
            return "wall", self._last_slot
        return "", self._last_slot

    def _wait_time(self) -> float:
        if self._owed_fill:
            return 0.0  # the owed tick goes out right away
        if self.clock_seen and time.monotonic() - self.t_clock_wall <= 0.5:
            # the next slot boundary in sim time (camera callbacks wake us earlier)
            t_ref = self._t_ref if self._t_ref is not None else 0.0
            t_next = t_ref + (self._last_slot + 1.5) * self.period
            return max(0.0, min(0.25, (t_next - self.now_sim()) / max(self.speedup, 1e-3)))
        if self.clock_seen:
            return max(0.0, min(0.25, self._last_tick_mono + self.period - time.monotonic()))
        t_ref = self._t_ref if self._t_ref is not None else 0.0
        t_next = t_ref + (self._last_slot + 1.5) * self.period
        return max(0.0, min(0.25, t_next - time.monotonic()))

    def _tick(self) -> None:
        link = self.link
        if time.monotonic() - self._mono_polled > 2.0 * self.period / max(self.speedup, 1.0):
            self._poll_link()  # else the attitude is at most 2 ticks old: drain after the send
        if link.tel.heartbeats and time.monotonic() - link.tel.t_heartbeat > self.opts.heartbeat_timeout_s:
            raise HeartbeatLost()
        with self._lock:
            cam, rng = self.camera, self.rng
        t_now = self.t_received()
        stale = self.measurements_stale()
        R_i = self._exposure_attitude(cam)
        p = self._p_ned()
        res = self.core.tick(R_i, p, cam, rng, self._fresh_shares(t_now), stale=stale)
        self._send(res.setpoint)
        t_sent = time.time()
        if cam is not None and cam.seq != self._used_cam_seq and self.post_send_yield_s > 0:
            # the bookkeeping and publishing below can wait for the others' setpoints
            time.sleep(self.post_send_yield_s)
        self._poll_link()  # off the latency path: the newest attitude for the next tick
        self._drain_bus()  # and the newest clock, range and shares
        latency = math.nan
        if cam is not None and cam.seq != self._used_cam_seq and not stale:
            latency = t_sent - cam.t_wall_pub
            self.latencies.append(latency)
            self._used_cam_seq = cam.seq
            self.dropped += res.dropped  # counted once per camera message, not again on fill ticks
        mono = time.monotonic()
        period = mono - self._last_tick_mono if math.isfinite(self._last_tick_mono) else math.nan
        self._last_tick_mono = mono
        if stale:
            self.stale_ticks += 1
        self._flags_and_events(res.setpoint.flags, stale)
        self._publish_share()
        if math.isfinite(latency):
            self._latency_unreported = latency
        t = self.now_sim() if self.clock_seen else mono
        if self.flags != self._state_flags or t - self._t_state >= self.state_period:
            # the State carries the newest camera tick's latency not reported yet (a sample of them
            # all: the full series is in the STOPPED event)
            self._publish_state(res, self._latency_unreported, period, cam)
            self._latency_unreported = math.nan
            self._t_state, self._state_flags = t, self.flags

    def _flags_and_events(self, sp_flags: int, stale: bool) -> None:
        link = self.link
        pause = (time.monotonic() - self._mono_last_send) * max(self.speedup, 1.0)
        if pause > self.GAP_S:  # this process was stopped between the send and here
            self._mono_gap, self._gap_len = time.monotonic(), pause
        f = sp_flags & (sp.FLAG_HOLD | sp.FLAG_STALE | sp.FLAG_MIN_SEPARATION | sp.FLAG_GEOFENCE | sp.FLAG_SATURATED)
        if stale:
            f |= STATE_STALE
        if link.mode_is_offboard():
            f |= STATE_OFFBOARD
        if link.tel.armed:
            f |= STATE_ARMED
        self.flags = f | self.flight_flags
        for name, bit, code, level in (("stale", STATE_STALE, EventCode.STALE, Level.WARNING),
                                       ("min_separation", sp.FLAG_MIN_SEPARATION, EventCode.MIN_SEPARATION, Level.WARNING),
                                       ("geofence", sp.FLAG_GEOFENCE, EventCode.GEOFENCE, Level.WARNING),
                                       ("offboard", STATE_OFFBOARD, EventCode.MODE_CHANGE, Level.INFO)):
            on = bool(f & bit)
            if on != self._active.get(name, name == "offboard"):
                self._active[name] = on
                if name == "stale":
                    self.event(EventCode.STALE if on else EventCode.RESUMED,
                               "measurements stale: holding" if on else "measurements fresh: resumed", level)
                elif name == "offboard":
                    # ours: seen within 2 s after our stream resumed (HEARTBEAT at >= 1 Hz shows it)
                    ours = not on and time.monotonic() - self._mono_gap < 2.0
                    if ours:
                        self._mono_dropped = time.monotonic()
                        self._mono_gap = -math.inf  # one gap, one re-engagement
                    self.event(code, f"mode {link.mode_name()}" + (f" after a {self._gap_len:.2f} s setpoint gap of ours"
                               if ours else ""), Level.WARNING if not on else Level.INFO)
                else:
                    self.event(code, f"{name} {'active' if on else 'cleared'}", level if on else Level.INFO)

    def _publish_share(self) -> None:
        """Publish i's Share on a new camera message (the only time its content is new), at most
        at [control] share_rate_hz in camera time."""
        with self._lock:
            cam, rng = self.camera, self.rng
        # the attitude these bearings were measured in (the exposure's), else the autopilot's newest
        q = self.link.tel.q_ned_body if self.link is not None else None
        if q is not None and cam is not None and cam.q_ned_body is not None:
            q = cam.q_ned_body
        if cam is None or q is None or cam.seq == self._shared_cam_seq or cam.t_sim - self._t_share_cam < self.share_period:
            return
        self._shared_cam_seq = cam.seq
        self._t_share_cam = cam.t_sim
        qa = np.asarray(q, dtype=float)
        qa = qa / np.linalg.norm(qa)  # float32 on the MAVLink wire: renormalize to the schema's 1e-6
        msg = self.core.share_message(self.seq_share, self.now_sim(), qa, cam, rng)
        if msg is None:
            return
        self.seq_share += 1
        try:
            self._pubs["share"].put(msg.encode())
        except Exception:
            pass

    def _publish_state(self, res: TickResult | None, latency: float = math.nan, period: float = math.nan,
                       cam: Camera | None = None) -> None:
        link = self.link
        tel = link.tel if link is not None else None
        q = np.full(4, np.nan)
        if tel is not None and tel.q_ned_body is not None:
            q = np.asarray(tel.q_ned_body, float)
            q = q / np.linalg.norm(q)
        st = State(agent=self.i, seq=self.seq_state, t_sim=self.now_sim() if self.clock_seen else 0.0, t_wall=time.time(),
                   t_meas=cam.t_sim if cam is not None else math.nan,
                   p_ned=np.asarray(self._p_ned() if tel is not None and tel.p_ned is not None else (math.nan,) * 3, float),
                   q_ned_body=q, setpoints_sent=self.setpoints_sent, rejected=self.rejected,
                   stale=self.stale_ticks, dropped=self.dropped, flags=self.flags,
                   control_mode=MODE_MULTIROTOR if self.opts.mode == "multirotor" else MODE_RIGID_BODY,
                   flight_mode=link.mode_name() if link is not None and link.tel.heartbeats else "",
                   loop_latency=latency, loop_period=period)
        if res is not None:
            s = res.setpoint
            st.v_body_cmd, st.w_body_cmd = res.v_body_cmd, res.w_body_cmd
            st.sp_v_ned = s.v_ned
            st.sp_yaw_rate = s.yaw_rate if s.yaw_rate is not None else math.nan
            st.sp_body_rates = s.w_body if s.w_body is not None else np.full(3, np.nan)
            st.max_bearing_error = res.max_bearing_error
        self.seq_state += 1
        try:
            self._pubs["state"].put(st.encode())
        except Exception:
            pass

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Hold setpoints (a few, 50 ms apart), final state and event, then close bus and link."""
        link = self.link
        try:
            if link is not None and link.target_system:
                self.flags |= sp.FLAG_HOLD | STATE_STOPPING
                for _ in range(5):
                    try:
                        self._send(sp.hold_setpoint(self.opts.mode))
                    except OSError:
                        break
                    time.sleep(0.02)
                if self._pubs:
                    self._publish_state(TickResult(sp.hold_setpoint(self.opts.mode), None, np.zeros(3),
                                                   np.zeros(3), math.nan, 0, "stopping"))
            if self._pubs and link is not None:
                lat = np.array(self.latencies)
                summary = ""
                if len(lat):
                    summary = (f"; latency p50 {np.percentile(lat, 50) * 1e3:.2f} ms p99 "
                               f"{np.percentile(lat, 99) * 1e3:.2f} ms over {len(lat)}")
                text = (f"stopped: {self.setpoints_sent} setpoints, {self.rejected} rejected, "
                        f"{self.stale_ticks} stale ticks{summary}")
                self.event(EventCode.STOPPED, text)
                print(f"swarm-bridge agent {self.i}: {text}", file=sys.stderr, flush=True)
        finally:
            if self._reliable is not None:  # the last events reach the bus before it closes
                self._reliable.close(timeout=2.0)
                self._reliable = None
            for s in self._subs:
                s.close()
            self._subs = []
            for p in self._pubs.values():
                try:
                    p.undeclare()
                except Exception:
                    pass
            self._pubs = {}
            if self._token is not None:
                try:
                    self._token.undeclare()
                except Exception:
                    pass
                self._token = None
            if self.session is not None:
                try:
                    self.session.close()
                except Exception:
                    pass
                self.session = None
            if link is not None:
                link.close()
                self.link = None
            for fd in (self._wake_r, self._wake_w):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._wake_r = self._wake_w = -1
