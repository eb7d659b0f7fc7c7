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
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from controllers import law_registry, so3
from controllers.agent_law import AgentInputs, agent_velocity_edges, level_edges, rotate, rotate_t
from controllers.laws import level_bearing_targets
from controllers.scenario import Scenario
from controllers.so3_rows import quat_to_rows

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

    def __post_init__(self) -> None:
        for v in vars(self).values():  # edge tables reach the law's inputs without a copy
            if isinstance(v, np.ndarray):
                v.flags.writeable = False
        # the ids and targets as Python ints and floats too: the tick gathers and sums in floats
        for name in ("out_ids", "dist_out_ids", "in_ids", "dist_in_ids", "share_ids", "bstar_out", "dstar_out",
                     "bstar_in", "dstar_in", "bstar_out_level", "bstar_in_level"):
            object.__setattr__(self, f"{name}_list", tuple(getattr(self, name).tolist()))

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


class TickResult:
    """One tick: the setpoint and what produced it (for State, tests and events). `inputs`: the
    law's AgentInputs (built on first access; None for a hold)."""

    __slots__ = ("setpoint", "v_body_cmd", "w_body_cmd", "max_bearing_error", "dropped", "hold_reason", "_law")

    def __init__(self, setpoint: sp.Setpoint, law: "_Law | None", v_body_cmd: np.ndarray, w_body_cmd: np.ndarray,
                 max_bearing_error: float, dropped: int, hold_reason: str = "") -> None:
        self.setpoint = setpoint
        self._law = law
        self.v_body_cmd = v_body_cmd  # law after limits, body FRD of i (NaN when held without attitude)
        self.w_body_cmd = w_body_cmd
        self.max_bearing_error = max_bearing_error
        self.dropped = dropped  # expected measurements missing this tick
        self.hold_reason = hold_reason  # "" | "stale" | "no attitude" | ...

    @property
    def inputs(self) -> AgentInputs | None:
        return None if self._law is None else self._law.inputs()


_NAN3 = np.full(3, np.nan)
_EMPTY_IDS = np.zeros(0, dtype=np.intp)
_EMPTY_DIR = np.zeros((0, 3))
_EMPTY_R = np.zeros(0)
_EMPTY_R33 = np.zeros((0, 3, 3))
for _a in (_NAN3, _EMPTY_IDS, _EMPTY_DIR, _EMPTY_R, _EMPTY_R33):
    _a.flags.writeable = False  # shared: never mutated


def quat_to_matrix(q) -> np.ndarray:
    """Unit quaternion w, x, y, z (body -> NED, normalized here) -> R (3, 3) (`quat_to_rows`)."""
    return np.array(quat_to_rows(q))


@dataclass(frozen=True)
class ShareEntry:
    """Neighbour j's Share reduced to its edge toward i: R_j (3, 3) body -> NED, b = b_ji
    [body of j], r = r_ji (NaN: none), flags EDGE_BEARING | EDGE_DISTANCE, t_meas sim s;
    R_rows, b_list: R_j and b_ji as Python floats (what the tick sums)."""

    j: int
    t_meas: float
    R_j: np.ndarray
    b: np.ndarray
    r: float
    flags: int
    R_rows: list = field(default=None, repr=False, compare=False)
    b_list: list = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.R_rows is None:
            object.__setattr__(self, "R_rows", np.asarray(self.R_j, float).tolist())
        if self.b_list is None:
            object.__setattr__(self, "b_list", np.asarray(self.b, float).tolist())


class OwnEdges(NamedTuple):
    """i's out-edges measured by its own Camera and Range (the measured ones), in Python floats.

    out: [(b_ij [body of i], r_ij m (NaN: none), b*_ij)] per kept bearing edge, out_ids its j;
    dout: [(b_ij, r_ij, d*_ij)] per kept distance edge, dout_ids; have, dhave: the kept rows of the
    table's out-edges; dropped: edges missing a measurement; near: [(b_ij, r_ij)] of neighbours
    closer than min_separation_m (by j). Vectors are 3-lists."""

    out: list
    out_ids: list
    dout: list
    dout_ids: list
    have: list
    dhave: list
    dropped: int
    near: list


class InEdges(NamedTuple):
    """i's in-edges from its neighbours' Shares (the shared ones), in Python floats.

    inn: [(R_j rows, b_ji [body of j], r_ji, b*_ji)] per kept bearing edge, in_ids its j; din:
    [(R_j rows, b_ji, r_ji, d*_ji)] per kept distance edge, din_ids; have, dhave: kept rows of the
    table's in-edges; dropped; near: [(R_j b_ji (direction i -> j, NED), r_ji)]."""

    inn: list
    in_ids: list
    din: list
    din_ids: list
    have: list
    dhave: list
    dropped: int
    near: list


class Inputs(NamedTuple):
    """What `build_inputs` returns: the law's inputs, the edges dropped, and for min-separation
    dir_ned (k, 3) unit vectors toward neighbours with a known range and their ranges r (k,)."""

    inputs: AgentInputs
    dropped: int
    dir_ned: np.ndarray
    r: np.ndarray


class _CameraIndex(NamedTuple):
    camera: Camera | None
    row: dict  # j -> row of j in camera.b_body (absent: not measured)
    b_rows: list  # camera.b_body as 3-lists


class _RangeIndex(NamedTuple):
    rng: Range | None
    r_of: dict  # j -> own range to j (absent: none)


class _OwnCache(NamedTuple):
    camera: Camera | None
    rng: Range | None
    edges: OwnEdges


class _InCache(NamedTuple):
    entries: tuple
    edges: InEdges


class _Law:
    """One law run: its edge tables, attitude, the command before the limits (v_ned, w_body or
    yaw rate, saturated), min-separation directions and the AgentInputs (built when asked for)."""

    __slots__ = ("core", "own", "inn", "R_i", "R_rows", "command", "dir_ned", "r_sep", "max_bearing_error",
                 "dropped", "_inputs")

    def __init__(self, core: "AgentCore", own: OwnEdges, inn: InEdges, R_i: np.ndarray) -> None:
        self.core, self.own, self.inn, self.R_i = core, own, inn, R_i
        self.R_rows = R_i.tolist()
        self.dropped = own.dropped + inn.dropped
        self._inputs = None
        # min-separation: own ranges (direction -R_i b_ij toward j) and ranges shared by heads
        if own.near or inn.near:
            d = [[-c for c in rotate(self.R_rows, b)] for b, _ in own.near] + [u for u, _ in inn.near]
            self.dir_ned = np.array(d)
            self.r_sep = np.array([r for _, r in own.near] + [r for _, r in inn.near])
        else:
            self.dir_ned, self.r_sep = _EMPTY_DIR, _EMPTY_R

    def inputs(self) -> AgentInputs:
        """The AgentInputs of this run (arrays, built once)."""
        if self._inputs is None:
            own, inn, tab = self.own, self.inn, self.core.tab
            self._inputs = AgentInputs(
                tab.i, self.R_i,
                np.array(own.out_ids, dtype=np.intp), _rows3([e[0] for e in own.out]), np.array([e[1] for e in own.out]),
                _rows3([e[2] for e in own.out]),
                np.array(own.dout_ids, dtype=np.intp), _rows3([e[0] for e in own.dout]),
                np.array([e[1] for e in own.dout]), np.array([e[2] for e in own.dout]),
                np.array(inn.in_ids, dtype=np.intp), _rows3([e[1] for e in inn.inn]), np.array([e[2] for e in inn.inn]),
                _rows3([e[3] for e in inn.inn]), _rows33([e[0] for e in inn.inn]),
                np.array(inn.din_ids, dtype=np.intp), _rows3([e[1] for e in inn.din]),
                np.array([e[2] for e in inn.din]), np.array([e[3] for e in inn.din]), _rows33([e[0] for e in inn.din]))
        return self._inputs


class AgentCore:
    """Agent i's per-tick computation, no I/O. `tick(...)` is what the control loop calls.

    Every message is treated as immutable: the edge tables of a Camera, a Range and a set of
    Share entries are built once per message (a fill tick reuses them), and the law's output
    is reused while its inputs are the same objects. An agent has a handful of edges: the
    tick gathers and sums them in Python floats (controllers.agent_law.agent_velocity_edges)."""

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
        self._law: _Law | None = None
        self._edges: tuple[OwnEdges, InEdges] | None = None  # of the last tick
        self.out_of_formation: frozenset[int] = frozenset()  # peers a flight goes on without (swarm_bridge.flight)

    # ------------------------------------------------------------------ inputs
    def share_entry(self, share: Share) -> "ShareEntry | None":
        """What agent i needs from neighbour j's Share, extracted once per message (the
        agent's bus handler does this, off the latency path). None if j says nothing of i."""
        try:
            k = share.ids.tolist().index(self.i)
        except ValueError:
            return None
        R_rows = quat_to_rows(share.q_ned_body)
        b = share.b_body[k].copy()
        return ShareEntry(j=int(share.agent), t_meas=float(share.t_meas), R_j=np.array(R_rows), b=b,
                          r=float(share.r_m[k]), flags=int(share.flags[k]), R_rows=R_rows, b_list=b.tolist())

    def build_inputs(self, R_i: np.ndarray, camera: Camera | None, rng: Range | None, shares: dict) -> Inputs:
        """Map bus messages onto AgentInputs (full attitude, body frames).

        shares: j -> Share (or its `share_entry`). Missing measurements drop their edge (counted).
        The edge tables of the own measurements and of the shares are rebuilt only when those
        messages change (a fill tick reuses both).
        """
        law = _Law(self, self._own_edges(camera, rng), self._in_edges(self._entries(shares)), np.asarray(R_i, float))
        return Inputs(law.inputs(), law.dropped, law.dir_ned, law.r_sep)

    def _entries(self, shares: dict) -> tuple:
        """The neighbours' share entries about i, in neighbour order (None: missing)."""
        out = []
        oof = self.out_of_formation
        for j in self.tab.neighbours:
            e = shares.get(j) if j not in oof else None
            if e is not None and not isinstance(e, ShareEntry):
                e = self.share_entry(e)
            out.append(e)
        return tuple(out)

    def _own_edges(self, camera: Camera | None, rng: Range | None) -> OwnEdges:
        """Out-edge tables from i's own Camera and Range, cached per message pair."""
        c = self._own
        if c is not None and c.camera is camera and c.rng is rng:
            return c.edges
        tab = self.tab
        cam = self._camera_index(camera)
        row, b_rows = cam.row, cam.b_rows
        r_of = self._range_of(rng)
        nan, needs_range = math.nan, self.needs_range
        out, out_ids, have = [], [], []
        for k, (j, bs) in enumerate(zip(tab.out_ids_list, tab.bstar_out_list)):
            pc = row.get(j)
            if pc is None:
                continue
            r = r_of.get(j, nan)
            if needs_range and r != r:
                continue
            out.append((b_rows[pc], r, bs))
            out_ids.append(j)
            have.append(k)
        dout, dout_ids, dhave = [], [], []
        for k, (j, ds) in enumerate(zip(tab.dist_out_ids_list, tab.dstar_out_list)):
            pc, r = row.get(j), r_of.get(j, nan)
            if pc is not None and r == r:
                dout.append((b_rows[pc], r, ds))
                dout_ids.append(j)
                dhave.append(k)
        dropped = len(tab.out_ids_list) - len(out) + len(tab.dist_out_ids_list) - len(dout)
        near = [(b_rows[row[j]], r_of[j]) for j in sorted(r_of) if r_of[j] < self.min_separation_m and j in row]
        edges = OwnEdges(out, out_ids, dout, dout_ids, have, dhave, dropped, near)
        self._own = _OwnCache(camera, rng, edges)
        return edges

    def _in_edges(self, ent: tuple) -> InEdges:
        """In-edge tables from the neighbours' share entries, cached while the entries are the
        same objects (the cache holds them, so identity cannot be reused)."""
        c = self._in
        if c is not None and len(c.entries) == len(ent) and all(a is b for a, b in zip(c.entries, ent)):
            return c.edges
        tab = self.tab
        got = [e for e in ent if e is not None]
        by_bear = {e.j: e for e in got if e.flags & EDGE_BEARING and (not self.needs_range or e.r == e.r)}
        by_dist = {e.j: e for e in got if e.flags & EDGE_DISTANCE and e.r == e.r}
        inn, in_ids, have = _shared_edges(by_bear, tab.in_ids_list, tab.bstar_in_list)
        din, din_ids, dhave = _shared_edges(by_dist, tab.dist_in_ids_list, tab.dstar_in_list)
        dropped = len(tab.in_ids_list) - len(inn) + len(tab.dist_in_ids_list) - len(din)
        near = [(rotate(e.R_rows, e.b_list), e.r) for e in got if e.r < self.min_separation_m]  # R_j b_ji: i -> j
        edges = InEdges(inn, in_ids, din, din_ids, have, dhave, dropped, near)
        self._in = _InCache(ent, edges)
        return edges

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
        # the law's output and the command before the limits depend only on the messages and R_i:
        # a fill tick (same camera, range, shares and exposure attitude, all treated as immutable)
        # reuses them; the limits run every tick (they see the newest position)
        own = self._own_edges(camera, rng)
        inn = self._in_edges(self._entries(shares))
        self._edges = (own, inn)
        c = self._law
        if c is None or c.own is not own or c.inn is not inn or c.R_i is not R_i:
            c = self._law = self._run_law(R_i, own, inn)
        v_ned, flags = sp.apply_limits(c.command[0], p_ned, c.dir_ned, c.r_sep, self.min_separation_m,
                                       self.box_min, self.box_max)
        if c.command[2]:
            flags |= sp.FLAG_SATURATED
        v_body_cmd = np.array(rotate_t(c.R_rows, v_ned.tolist()))
        if self.mode == "rigid-body":
            w_b = c.command[1]
            setp = sp.Setpoint(v_ned=v_ned, yaw_rate=None, w_body=w_b, flags=flags)
            w_cmd = w_b
        else:
            yr = c.command[1]
            setp = sp.Setpoint(v_ned=v_ned, yaw_rate=yr, w_body=None, flags=flags)
            w_cmd = R_i[2] * yr  # R_i^T e3 psi_dot: body rates of a pure yaw motion
        return TickResult(setp, c, v_body_cmd, w_cmd, c.max_bearing_error, c.dropped)

    def _run_law(self, R_i: np.ndarray, own: OwnEdges, inn: InEdges) -> _Law:
        """The law on these edge tables and the command it gives before the limits."""
        law = _Law(self, own, inn, R_i)
        if self.mode == "rigid-body":
            v_body, w_body = agent_velocity_edges(self.law, self.k_bearing, self.k_distance, law.R_rows, own.out,
                                                  own.dout, inn.inn, inn.din)
            err2 = max(((b0 - s0) ** 2 + (b1 - s1) ** 2 + (b2 - s2) ** 2 for (b0, b1, b2), _, (s0, s1, s2) in own.out),
                       default=math.nan)
            law.command = sp.rigid_body_command(R_i, v_body, w_body, self.max_speed, self.max_rate)
        else:
            tab = self.tab
            Rz_i, out, dout, inn_l, din = level_edges(law.R_rows, own.out, own.dout, inn.inn, inn.din,
                                                      [tab.bstar_out_level_list[k] for k in own.have],
                                                      [tab.bstar_in_level_list[k] for k in inn.have])
            v_level, w_level = agent_velocity_edges(self.law, self.k_bearing, self.k_distance, Rz_i, out, dout, inn_l, din)
            err2 = max(((b0 - s0) ** 2 + (b1 - s1) ** 2 + (b2 - s2) ** 2 for (b0, b1, b2), _, (s0, s1, s2) in out),
                       default=math.nan)
            psi = math.atan2(law.R_rows[1][0], law.R_rows[0][0])  # so3.yaw_of
            law.command = sp.multirotor_command(psi, v_level, w_level[2], self.max_speed, self.max_rate)
        law.max_bearing_error = math.sqrt(err2)
        return law

    def _camera_index(self, camera: Camera | None) -> _CameraIndex:
        """Row of each j in camera.b_body, computed once per message."""
        c = self._cam
        if c is not None and c.camera is camera:
            return c
        if camera is not None and len(camera.ids):
            row = {j: k for k, j in enumerate(camera.ids.tolist())}
            for j in self.out_of_formation:  # a failed peer is no neighbour any more: its edges drop
                row.pop(j, None)
            c = _CameraIndex(camera, row, camera.b_body.tolist())
        else:
            c = _CameraIndex(camera, {}, [])
        self._cam = c
        return c

    def _range_of(self, rng: Range | None) -> dict:
        """j -> own range to j (ids outside 0..n-1 ignored); once per message."""
        c = self._rng
        if c is not None and c.rng is rng:
            return c.r_of
        n = self.tab.n
        r_of = {}
        if rng is not None and len(rng.ids):
            r_of = {j: r for j, r in zip(rng.ids.tolist(), rng.r_m.tolist()) if 0 <= j < n}
        self._rng = _RangeIndex(rng, r_of)
        return r_of

    def share_message(self, seq: int, t_sim: float, q_ned_body, camera: Camera | None, rng: Range | None) -> Share | None:
        """What i shares: its attitude and its latest measurement of each out-edge neighbour."""
        tab = self.tab
        if camera is None or q_ned_body is None:
            return None
        row = self._camera_index(camera).row
        r_of = self._range_of(rng)
        ids = tab.share_ids_list
        have = [k for k, j in enumerate(ids) if j in row]
        rows = [row[ids[k]] for k in have]
        nan = math.nan
        r_m = np.array([r_of.get(ids[k], nan) for k in have])
        # the camera measured exactly the shared edges, in order (the sensors' usual message): its
        # rows and the table's as they are (both read-only here), else the measured subset
        b_body = camera.b_body if rows == list(range(len(camera.b_body))) else camera.b_body[rows]
        if len(have) == len(ids):
            return Share(agent=self.i, seq=seq, t_sim=t_sim, t_meas=camera.t_sim, q_ned_body=np.asarray(q_ned_body, float),
                         ids=tab.share_ids, flags=tab.share_flags, b_body=b_body, r_m=r_m, bstar_body=tab.share_bstar,
                         dstar_m=tab.share_dstar)
        return Share(agent=self.i, seq=seq, t_sim=t_sim, t_meas=camera.t_sim, q_ned_body=np.asarray(q_ned_body, float),
                     ids=tab.share_ids[have], flags=tab.share_flags[have], b_body=b_body, r_m=r_m,
                     bstar_body=tab.share_bstar[have], dstar_m=tab.share_dstar[have])


def _shared_edges(by_j: dict, ids: tuple, targets: tuple) -> tuple[list, list, list]:
    """The table's in-edges (ids, their targets) that a share entry of `by_j` covers:
    ([(R_j rows, b_ji, r_ji, target)], [j], [row in the table])."""
    edges, kept, have = [], [], []
    for k, (j, target) in enumerate(zip(ids, targets)):
        e = by_j.get(j)
        if e is not None:
            edges.append((e.R_rows, e.b_list, e.r, target))
            kept.append(j)
            have.append(k)
    return edges, kept, have


def _rows3(rows: list) -> np.ndarray:
    """(k, 3) from k vectors ((0, 3) for none)."""
    return np.array(rows, dtype=float) if rows else _EMPTY_DIR


def _rows33(rows: list) -> np.ndarray:
    """(k, 3, 3) from k matrices ((0, 3, 3) for none)."""
    return np.array(rows, dtype=float) if rows else _EMPTY_R33
