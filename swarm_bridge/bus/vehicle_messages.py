"""What each vehicle publishes about itself: Share (what neighbours' head terms need), State (the
agent's status row) and Pose (a pose in the shared NED frame).

Layouts: swarm_bridge/bus/schema.py's docstring and docs/bus.md.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from dataclasses import field
from typing import ClassVar

import numpy as np

from .codes import (
    EDGE_BEARING, EDGE_DISTANCE, MODE_MULTIROTOR, MODE_UNKNOWN, MsgType, SchemaError, _STATE_FLAGS_ALL)
from .wire import (
    Decodes, _all_finite, _check_count, _columns, _check_id, _check_id_list, _check_unit_flat, _enc_text, _f64,
    _finite, _not_inf, _pack_header, _t3, _text, _u16, _unit_q)


# ------------------------------------------------------------------ Share

_SHARE = struct.Struct("<HHQdd4d")  # 60 bytes
_EDGE_FLAGS = frozenset((EDGE_BEARING, EDGE_DISTANCE, EDGE_BEARING | EDGE_DISTANCE))


@dataclass(slots=True)
class Share(Decodes):
    """What agent j (`agent`) shares for its neighbours' head terms.

    q_ned_body (4,) w,x,y,z attitude of j (body FRD -> NED); per out-edge (j, k) measured this
    cycle: ids (k,), flags (k,) EDGE_BEARING | EDGE_DISTANCE, b_body (k, 3) b_jk in body of j,
    r_m (k,) r_jk (NaN: no range), bstar_body (k, 3) b*_jk, dstar_m (k,) d*_jk (NaN unless a
    distance edge). A head i of edge (j, i) reads b_ji, r_ji, R_j (and b*, d*) from here.
    """

    TYPE: ClassVar[MsgType] = MsgType.SHARE
    agent: int
    seq: int
    t_sim: float
    t_meas: float
    q_ned_body: np.ndarray
    ids: np.ndarray
    flags: np.ndarray
    b_body: np.ndarray
    r_m: np.ndarray
    bstar_body: np.ndarray
    dstar_m: np.ndarray

    def encode(self) -> bytes:
        k = len(self.ids)
        q = self.q_ned_body
        head = _SHARE.pack(self.agent, k, self.seq, self.t_sim, self.t_meas, float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        return b"".join((
            _pack_header(4, _SHARE.size + 68 * k), head,
            _f64(self.b_body, (k, 3)).tobytes(), _f64(self.bstar_body, (k, 3)).tobytes(),
            _f64(self.r_m, (k,)).tobytes(), _f64(self.dstar_m, (k,)).tobytes(),
            _u16(self.ids, k), _u16(self.flags, k)))

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Share":
        agent, seq, t_sim, t_meas, q, k, _ = _share_fields(body, n)
        f = np.frombuffer(body, "<f8", 8 * k, _SHARE.size).copy()
        u = np.frombuffer(body, "<u2", 2 * k, _SHARE.size + 64 * k).astype(np.int64)
        return cls(agent, seq, t_sim, t_meas, np.array(q), u[:k], u[k:], f[:3 * k].reshape(k, 3), f[6 * k:7 * k],
                   f[3 * k:6 * k].reshape(k, 3), f[7 * k:])


class ShareEncoder:
    """`Share.encode` for one sender (same bytes), its table's columns encoded once: b*, d*, ids
    and flags come from the sender's formation table, the same array objects from one Share to
    the next while the same edges are measured; only the header, b and r are new per message.
    It holds the arrays it encoded (so their identity cannot be reused), whose content must not
    change (a table's does not)."""

    __slots__ = ("_arrays", "_head", "_bstar", "_tail")

    def __init__(self) -> None:
        self._arrays: tuple = ()

    def encode(self, m: Share) -> bytes:
        arrays = (m.bstar_body, m.dstar_m, m.ids, m.flags)
        k = len(m.ids)
        c = self._arrays
        if not c or c[0] is not arrays[0] or c[1] is not arrays[1] or c[2] is not arrays[2] or c[3] is not arrays[3]:
            self._arrays = arrays
            self._head = _pack_header(4, _SHARE.size + 68 * k)
            self._bstar = _f64(m.bstar_body, (k, 3)).tobytes()
            self._tail = _f64(m.dstar_m, (k,)).tobytes() + _u16(m.ids, k) + _u16(m.flags, k)
        q = m.q_ned_body
        return b"".join((
            self._head, _SHARE.pack(m.agent, k, m.seq, m.t_sim, m.t_meas, float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            _f64(m.b_body, (k, 3)).tobytes(), self._bstar, _f64(m.r_m, (k,)).tobytes(), self._tail))


@dataclass(slots=True)
class ShareColumns(Decodes):
    """A Share checked exactly as `Share.decode` checks it, its fields left as the Python values
    the checks read (no arrays): for a consumer that reads one or two entries of each Share (an
    agent keeps the entry about itself). q_ned_body (w, x, y, z) of the sender j; count k;
    columns: b_jk (3k, row-major, body FRD of j), b*_jk (3k), r_jk (k), d*_jk (k), ids (k),
    flags (k), in the wire's order (`row(i)`, `b_of(e)`, `r_of(e)`, `flags_of(e)`)."""

    TYPE: ClassVar[MsgType] = MsgType.SHARE
    agent: int
    seq: int
    t_sim: float
    t_meas: float
    q_ned_body: tuple
    count: int
    columns: tuple

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "ShareColumns":
        return cls(*_share_fields(body, n))

    def row(self, i: int) -> int:
        """The entry about agent i, or -1 if j says nothing of i."""
        k = self.count
        try:
            return self.columns.index(i, 8 * k, 9 * k) - 8 * k
        except ValueError:
            return -1

    def b_of(self, e: int) -> tuple:
        return self.columns[3 * e:3 * e + 3]

    def r_of(self, e: int) -> float:
        return self.columns[6 * self.count + e]

    def flags_of(self, e: int) -> int:
        return self.columns[9 * self.count + e]


def _share_fields(body: memoryview, n: int | None) -> tuple:
    """A Share's body checked (everything `Share.decode` promises) -> (agent, seq, t_sim, t_meas,
    q (4 floats), k, columns): the k entries' b (3k), bstar (3k), r (k), dstar (k), ids (k),
    flags (k) in one tuple, in the wire's order."""
    if len(body) < _SHARE.size:
        raise SchemaError(f"Share: body truncated ({len(body)} bytes < {_SHARE.size})", reason="length")
    agent, k, seq, t_sim, t_meas, q0, q1, q2, q3 = _SHARE.unpack_from(body, 0)
    q = (q0, q1, q2, q3)
    _check_id("Share.agent", agent, n)
    if t_sim - t_sim != 0.0 or t_meas - t_meas != 0.0:  # NaN or inf
        raise SchemaError("Share.t_sim/t_meas: not finite")
    _unit_q("Share.q_ned_body", q)
    _check_count("Share", body, _SHARE.size + 68 * k, k)
    if not k:
        return agent, seq, t_sim, t_meas, q, 0, ()
    v = _columns(k, 8, 2).unpack_from(body, _SHARE.size)
    bb = v[:6 * k]
    if not _all_finite(bb):
        raise SchemaError("Share.b/bstar: not finite")
    _check_unit_flat("Share.b|bstar", bb, 2 * k)  # rows 0..k-1 b, k..2k-1 bstar
    for x in v[6 * k:8 * k]:  # r, dstar: NaN allowed (compares False), else finite > 0
        if x <= 0.0 or x == math.inf:
            raise SchemaError("Share.r/dstar: must be > 0 and finite, or NaN")
    flags = v[9 * k:]
    if not _EDGE_FLAGS.issuperset(flags):
        raise SchemaError("Share.flags: must be a nonzero combination of EDGE_BEARING (1) and EDGE_DISTANCE (2)")
    for fl, dstar in zip(flags, v[7 * k:8 * k]):
        if fl & EDGE_DISTANCE and dstar != dstar:
            raise SchemaError("Share.dstar: a distance edge needs d*")
    _check_id_list("Share.id", v[8 * k:9 * k], n, agent)
    return agent, seq, t_sim, t_meas, q, k, v


# ------------------------------------------------------------------ State

_STATE_I = struct.Struct("<HBBIQQQQQ")  # 48 bytes
_STATE_F = struct.Struct("<26d")  # 208 bytes
_STATE_SIZE = _STATE_I.size + _STATE_F.size  # 256
_NAN3 = (math.nan,) * 3
_NAN4 = (math.nan,) * 4


@dataclass(slots=True)
class State(Decodes):
    """Agent i's state for recording/monitoring (see the module docstring for units and frames).

    NaN in any float field except t_sim/t_wall means "not known yet"; flags is a STATE_* bitfield.
    """

    TYPE: ClassVar[MsgType] = MsgType.STATE
    agent: int
    seq: int = 0
    t_sim: float = 0.0
    t_wall: float = 0.0
    t_meas: float = math.nan
    p_ned: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    q_ned_body: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    v_body_cmd: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    w_body_cmd: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sp_v_ned: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sp_yaw_rate: float = math.nan
    sp_body_rates: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    max_bearing_error: float = math.nan
    loop_latency: float = math.nan
    loop_period: float = math.nan
    setpoints_sent: int = 0
    rejected: int = 0
    stale: int = 0
    dropped: int = 0
    flags: int = 0
    control_mode: int = MODE_UNKNOWN
    flight_mode: str = ""

    def encode(self) -> bytes:
        mode = _enc_text(self.flight_mode, 255)
        q = self.q_ned_body
        head = _STATE_I.pack(self.agent, self.control_mode, len(mode), self.flags, self.seq,
                             self.setpoints_sent, self.rejected, self.stale, self.dropped)
        floats = _STATE_F.pack(
            self.t_sim, self.t_wall, self.t_meas, *_t3(self.p_ned),
            float(q[0]), float(q[1]), float(q[2]), float(q[3]),
            *_t3(self.v_body_cmd), *_t3(self.w_body_cmd), *_t3(self.sp_v_ned), self.sp_yaw_rate,
            *_t3(self.sp_body_rates), self.max_bearing_error, self.loop_latency, self.loop_period)
        return b"".join((_pack_header(5, _STATE_SIZE + len(mode)), head, floats, mode))

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "State":
        if len(body) < _STATE_SIZE:
            raise SchemaError(f"State: body truncated ({len(body)} bytes < {_STATE_SIZE})", reason="length")
        agent, cmode, L, flags, seq, sent, rejected, stale, dropped = _STATE_I.unpack_from(body, 0)
        if len(body) != _STATE_SIZE + L:
            raise SchemaError(f"State.flight_mode: length {L} needs {_STATE_SIZE + L} body bytes, got {len(body)}", reason="length")
        _check_id("State.agent", agent, n)
        if cmode > MODE_MULTIROTOR:
            raise SchemaError(f"State.control_mode: unknown mode {cmode}")
        if flags & ~_STATE_FLAGS_ALL:
            raise SchemaError(f"State.flags: unknown bits 0x{flags & ~_STATE_FLAGS_ALL:x}")
        f = _STATE_F.unpack_from(body, _STATE_I.size)
        _finite("State.t_sim", f[0])
        _finite("State.t_wall", f[1])
        _not_inf("State", f)
        _unit_q("State.q_ned_body", f[6:10], allow_nan=True)
        text = _text("State", "flight_mode", body, _STATE_SIZE, L)
        a = np.array(f, dtype=np.float64)
        return cls(agent=agent, seq=seq, t_sim=f[0], t_wall=f[1], t_meas=f[2], p_ned=a[3:6], q_ned_body=a[6:10],
                   v_body_cmd=a[10:13], w_body_cmd=a[13:16], sp_v_ned=a[16:19], sp_yaw_rate=f[19],
                   sp_body_rates=a[20:23], max_bearing_error=f[23], loop_latency=f[24], loop_period=f[25],
                   setpoints_sent=sent, rejected=rejected, stale=stale, dropped=dropped, flags=flags,
                   control_mode=cmode, flight_mode=text)


# ------------------------------------------------------------------ Pose

_POSE = struct.Struct("<HHIQdd3d4d3d")  # 112 bytes
POSE_STALE, POSE_EXTRAPOLATED = 1, 2


@dataclass(slots=True)
class Pose(Decodes):
    """A vehicle's pose in the shared NED frame: p_ned (3,) m, q_ned_body (4,) w, x, y, z body
    FRD -> NED (unit), v_ned (3,) m/s at t_sim [s, bus clock]; flags POSE_STALE | POSE_EXTRAPOLATED."""

    TYPE: ClassVar[MsgType] = MsgType.POSE
    agent: int
    seq: int
    t_sim: float
    t_wall: float
    p_ned: np.ndarray
    q_ned_body: np.ndarray
    v_ned: np.ndarray
    flags: int = 0

    def encode(self) -> bytes:
        return _pack_header(9, _POSE.size) + _POSE.pack(
            self.agent, self.flags, 0, self.seq, self.t_sim, self.t_wall, *map(float, self.p_ned),
            *map(float, self.q_ned_body), *map(float, self.v_ned))

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Pose":
        if len(body) != _POSE.size:
            raise SchemaError(f"Pose: body is {len(body)} bytes, expected {_POSE.size}", reason="length")
        agent, flags, _reserved, seq, t_sim, t_wall, *f = _POSE.unpack_from(body, 0)
        _check_id("Pose.agent", agent, n)
        if flags & ~(POSE_STALE | POSE_EXTRAPOLATED):
            raise SchemaError(f"Pose.flags: unknown bits {flags:#x}")
        _finite("Pose.t_sim", t_sim)
        _finite("Pose.t_wall", t_wall)
        _finite("Pose.p_ned|v_ned", *f[0:3], *f[7:10])
        _unit_q("Pose.q_ned_body", f[3:7])
        return cls(agent, seq, t_sim, t_wall, np.array(f[0:3]), np.array(f[3:7]), np.array(f[7:10]), flags)
