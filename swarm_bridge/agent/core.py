"""Agent i's per-tick computation, no I/O: bus messages -> per-agent law -> limits -> setpoint.

`AgentCore.tick(...)` maps the bus messages the agent holds (its own Camera and Range, its
in-neighbours' Shares) onto `controllers.agent_law.AgentInputs`, runs the law and the limits, and
returns the setpoint. In rigid-body mode the law's (v_body, w_body) becomes v_ned = R_i v_body
plus body rates; in multirotor mode the inputs are de-rotated into the level frames (R^3 x S^1)
and the result is v_ned = Rz(psi_i) v_level plus the earth-frame yaw rate. R_i is the attitude
the bearings were measured in: the camera's exposure attitude when the Camera carries it
(docs/bus.md), else the autopilot's newest ATTITUDE_QUATERNION.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from controllers import law_registry, so3
from controllers.agent_law import AgentInputs, agent_velocity, agent_velocity_r3s1, level_inputs
from controllers.laws import level_bearing_targets
from controllers.scenario import Scenario

from .. import setpoints as sp
from ..bus.schema import EDGE_BEARING, EDGE_DISTANCE, Camera, Range, Share

__all__ = ["MODES", "AgentTables", "AgentCore", "TickResult", "ShareEntry", "OwnEdges", "InEdges", "Inputs",
           "quat_to_matrix"]

MODES = ("rigid-body", "multirotor")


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


class OwnEdges(NamedTuple):
    """i's out-edges measured by its own Camera and Range (rows kept: the measured ones).

    out_ids (a,), b_out (a, 3) b_ij [body of i], r_out (a,) m (NaN: none), bstar_out (a, 3);
    dout_ids (c,), b_dout (c, 3), r_dout (c,), dstar_out (c,): distance edges; dropped: edges
    missing a measurement; have (a0,) mask over the table's out-edges; near_b (k, 3), near_r (k,):
    bearings and ranges of neighbours closer than min_separation_m."""

    out_ids: np.ndarray
    b_out: np.ndarray
    r_out: np.ndarray
    bstar_out: np.ndarray
    dout_ids: np.ndarray
    b_dout: np.ndarray
    r_dout: np.ndarray
    dstar_out: np.ndarray
    dropped: int
    have: np.ndarray
    near_b: np.ndarray
    near_r: np.ndarray


class InEdges(NamedTuple):
    """i's in-edges from its neighbours' Shares (rows kept: the shared ones).

    in_ids (h,), b_in (h, 3) b_ji [body of j], r_in (h,), bstar_in (h, 3), R_in (h, 3, 3) R_j;
    din_ids (g,), b_din, r_din, dstar_in, R_din: distance edges; dropped; have (h0,) mask over the
    table's in-edges; near_ned (k, 3) R_j b_ji (direction i -> j, NED), near_r (k,)."""

    in_ids: np.ndarray
    b_in: np.ndarray
    r_in: np.ndarray
    bstar_in: np.ndarray
    R_in: np.ndarray
    din_ids: np.ndarray
    b_din: np.ndarray
    r_din: np.ndarray
    dstar_in: np.ndarray
    R_din: np.ndarray
    dropped: int
    have: np.ndarray
    near_ned: np.ndarray
    near_r: np.ndarray


class Inputs(NamedTuple):
    """What `build_inputs` returns: the law's inputs, the edges dropped, and for min-separation
    dir_ned (k, 3) unit vectors toward neighbours with a known range and their ranges r (k,)."""

    inputs: AgentInputs
    dropped: int
    dir_ned: np.ndarray
    r: np.ndarray


class _CameraIndex(NamedTuple):
    camera: Camera | None
    cidx: np.ndarray  # (n,) row of j in camera.b_body, -1 if absent
    b_body: np.ndarray


class _RangeIndex(NamedTuple):
    rng: Range | None
    r_of: np.ndarray  # (n + 1,) own range to j, NaN if none


class _OwnCache(NamedTuple):
    camera: Camera | None
    rng: Range | None
    edges: OwnEdges


class _InCache(NamedTuple):
    entries: tuple
    edges: InEdges


class _LawCache(NamedTuple):
    own: OwnEdges
    inn: InEdges
    R_i: np.ndarray
    law_out: tuple
    max_bearing_error: float


class AgentCore:
    """Agent i's per-tick computation, no I/O. `tick(...)` is what the control loop calls.

    Every message is treated as immutable: the edge tables of a Camera, a Range and a set of
    Share entries are built once per message (a fill tick reuses them), and the law's output
    is reused while its inputs are the same objects."""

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
        self.needs_range = law_registry.spec(self.law).needs_range
        self._cam: _CameraIndex | None = None
        self._rng: _RangeIndex | None = None
        self._own: _OwnCache | None = None
        self._in: _InCache | None = None
        self._law: _LawCache | None = None
        self._edges: tuple[OwnEdges, InEdges] | None = None  # of the last build_inputs
        self.out_of_formation: frozenset[int] = frozenset()  # peers a flight goes on without (swarm_bridge.flight)

    # ------------------------------------------------------------------ inputs
    def share_entry(self, share: Share) -> "ShareEntry | None":
        """What agent i needs from neighbour j's Share, extracted once per message (the
        agent's bus handler does this, off the latency path). None if j says nothing of i."""
        try:
            k = share.ids.tolist().index(self.i)
        except ValueError:
            return None
        return ShareEntry(j=int(share.agent), t_meas=float(share.t_meas), R_j=quat_to_matrix(share.q_ned_body),
                          b=share.b_body[k].copy(), r=float(share.r_m[k]), flags=int(share.flags[k]))

    def build_inputs(self, R_i: np.ndarray, camera: Camera | None, rng: Range | None, shares: dict) -> Inputs:
        """Map bus messages onto AgentInputs (full attitude, body frames).

        shares: j -> Share (or its `share_entry`). Missing measurements drop their edge (counted).
        The edge tables of the own measurements and of the shares are rebuilt only when those
        messages change (a fill tick reuses both).
        """
        own = self._own_edges(camera, rng)
        inn = self._in_edges(self._entries(shares))
        self._edges = (own, inn)
        inputs = AgentInputs(self.i, R_i, own.out_ids, own.b_out, own.r_out, own.bstar_out, own.dout_ids, own.b_dout,
                             own.r_dout, own.dstar_out, inn.in_ids, inn.b_in, inn.r_in, inn.bstar_in, inn.R_in,
                             inn.din_ids, inn.b_din, inn.r_din, inn.dstar_in, inn.R_din)
        # min-separation: own ranges (direction -R_i b_ij toward j) and ranges shared by heads
        if len(own.near_r) or len(inn.near_r):
            dir_ned = np.concatenate([-(own.near_b @ R_i.T), inn.near_ned])
            r_sep = np.concatenate([own.near_r, inn.near_r])
        else:
            dir_ned, r_sep = _EMPTY_DIR, _EMPTY_R
        return Inputs(inputs, own.dropped + inn.dropped, dir_ned, r_sep)

    def _entries(self, shares: dict) -> tuple:
        """The neighbours' share entries about i, in neighbour order (None: missing)."""
        out = []
        for j in self.tab.neighbours:
            e = shares.get(j) if j not in self.out_of_formation else None
            if e is not None and not isinstance(e, ShareEntry):
                e = self.share_entry(e)
            out.append(e)
        return tuple(out)

    def _own_edges(self, camera: Camera | None, rng: Range | None) -> OwnEdges:
        """Out-edge arrays from i's own Camera and Range, cached per message pair."""
        c = self._own
        if c is not None and c.camera is camera and c.rng is rng:
            return c.edges
        tab, n = self.tab, self.tab.n
        cam = self._camera_index(camera)
        cidx, cam_b = cam.cidx, cam.b_body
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
        out = OwnEdges(tab.out_ids[have], b_out[have], r_out[have], tab.bstar_out[have],
                       tab.dist_out_ids[hd], cam_b[pd[hd]], r_of[tab.dist_out_ids[hd]], tab.dstar_out[hd],
                       dropped, have, cam_b[cidx[near]], r_of[near])
        self._own = _OwnCache(camera, rng, out)
        return out

    def _in_edges(self, ent: tuple) -> InEdges:
        """In-edge arrays from the neighbours' share entries, cached while the entries are the
        same objects (the cache holds them, so identity cannot be reused)."""
        c = self._in
        if c is not None and len(c.entries) == len(ent) and all(a is b for a, b in zip(c.entries, ent)):
            return c.edges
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
        out = InEdges(tab.in_ids[hi], np.array([e.b for e in eb]).reshape(-1, 3), np.array([e.r for e in eb]),
                      tab.bstar_in[hi], np.array([e.R_j for e in eb]).reshape(-1, 3, 3),
                      tab.dist_in_ids[hdi], np.array([e.b for e in ed]).reshape(-1, 3), np.array([e.r for e in ed]),
                      tab.dstar_in[hdi], np.array([e.R_j for e in ed]).reshape(-1, 3, 3),
                      dropped, hi, np.array([e.R_j @ e.b for e in es]).reshape(-1, 3),  # R_j b_ji: i -> j
                      np.array([e.r for e in es]))
        self._in = _InCache(ent, out)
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
        own, inn = self._edges
        c = self._law
        if c is not None and c.own is own and c.inn is inn and c.R_i is R_i:
            law_out, err = c.law_out, c.max_bearing_error
        else:
            if self.mode == "rigid-body":
                law_out = agent_velocity(inputs, self.law, self.k_bearing, self.k_distance)
                err_b, err_t = inputs.b_out, inputs.bstar_out
            else:
                lev = level_inputs(inputs, self.tab.bstar_out_level[own.have], self.tab.bstar_in_level[inn.have])
                law_out = agent_velocity_r3s1(lev, self.law, self.k_bearing, self.k_distance)
                err_b, err_t = lev.b_out, lev.bstar_out
            err = float(np.sqrt(np.max(np.sum((err_b - err_t) ** 2, axis=1)))) if len(err_b) else math.nan
            self._law = _LawCache(own, inn, R_i, law_out, err)
        if self.mode == "rigid-body":
            v_body, w_body = law_out
            setp = sp.rigid_body_setpoint(R_i, v_body, w_body, self.max_speed, self.max_rate, **lim)
            w_cmd = setp.w_body
        else:
            v_level, yaw_rate = law_out
            psi = float(so3.yaw_of(R_i))
            setp = sp.multirotor_setpoint(psi, v_level, yaw_rate, self.max_speed, self.max_rate, **lim)
            w_cmd = R_i[2] * setp.yaw_rate  # R_i^T e3 psi_dot: body rates of a pure yaw motion
        return TickResult(setp, inputs, R_i.T @ setp.v_ned, w_cmd, err, dropped)

    def _camera_index(self, camera: Camera | None) -> _CameraIndex:
        """Row of each j in camera.b_body (or -1), computed once per message."""
        c = self._cam
        if c is not None and c.camera is camera:
            return c
        if camera is not None and len(camera.ids):
            c = _CameraIndex(camera, _lookup(self.tab.n, camera.ids), camera.b_body)
            if self.out_of_formation:  # a failed peer is no neighbour any more: its edges drop
                c.cidx[list(self.out_of_formation)] = -1
        else:
            c = _CameraIndex(camera, np.full(self.tab.n, -1, np.intp), np.zeros((1, 3)))
        self._cam = c
        return c

    def _range_of(self, rng: Range | None) -> np.ndarray:
        """r_of (n + 1,): own range to j, NaN if none (r_of[n] stays NaN); once per message."""
        c = self._rng
        if c is not None and c.rng is rng:
            return c.r_of
        n = self.tab.n
        r_of = np.full(n + 1, np.nan)
        if rng is not None and len(rng.ids):
            ok = (rng.ids >= 0) & (rng.ids < n)
            r_of[rng.ids[ok]] = rng.r_m[ok]
        self._rng = _RangeIndex(rng, r_of)
        return r_of

    def share_message(self, seq: int, t_sim: float, q_ned_body, camera: Camera | None, rng: Range | None) -> Share | None:
        """What i shares: its attitude and its latest measurement of each out-edge neighbour."""
        tab = self.tab
        if camera is None or q_ned_body is None:
            return None
        pc = self._camera_index(camera).cidx[tab.share_ids]
        have = pc >= 0
        r = self._range_of(rng)[tab.share_ids]
        return Share(agent=self.i, seq=seq, t_sim=t_sim, t_meas=camera.t_sim, q_ned_body=np.asarray(q_ned_body, float),
                     ids=tab.share_ids[have], flags=tab.share_flags[have], b_body=camera.b_body[pc[have]],
                     r_m=r[have], bstar_body=tab.share_bstar[have], dstar_m=tab.share_dstar[have])
