"""What a run publishes about itself: Event (something that happened), Metrics (the monitor's row)
and Formation (the scenario's target, served to every process).

Layouts: swarm_bridge/bus/schema.py's docstring and docs/bus.md.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from dataclasses import field
from typing import ClassVar

import numpy as np

from .codes import EventCode, Level, MsgType, SOURCE_SENSORS, SchemaError, UNIT_TOL
from .wire import (
    Decodes, _check_finite_arr, _check_id, _check_unit_rows, _enc_text, _f64, _finite, _not_inf,
    _pack_header, _t3, _text)


# ------------------------------------------------------------------ Event

_EVENT = struct.Struct("<hBBHHdd")  # 24 bytes
_LEVELS = frozenset(int(x) for x in Level)


@dataclass(slots=True)
class Event(Decodes):
    """Something that happened. source: agent id, or SOURCE_SITL/-REHEARSAL/-RECORDER (<0)."""

    TYPE: ClassVar[MsgType] = MsgType.EVENT
    source: int
    t_sim: float
    level: int = Level.INFO
    code: int = EventCode.GENERIC
    text: str = ""
    t_wall: float = 0.0

    def encode(self) -> bytes:
        text = _enc_text(self.text, 65535)
        head = _EVENT.pack(self.source, int(self.level), 0, int(self.code), len(text), self.t_sim, self.t_wall)
        return b"".join((_pack_header(6, _EVENT.size + len(text)), head, text))

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Event":
        if len(body) < _EVENT.size:
            raise SchemaError(f"Event: body truncated ({len(body)} bytes < {_EVENT.size})", reason="length")
        source, level, reserved, code, L, t_sim, t_wall = _EVENT.unpack_from(body, 0)
        if len(body) != _EVENT.size + L:
            raise SchemaError(f"Event.text: length {L} needs {_EVENT.size + L} body bytes, got {len(body)}", reason="length")
        _check_id("Event.source", source, n, lo=SOURCE_SENSORS)
        if level not in _LEVELS:
            raise SchemaError(f"Event.level: unknown level {level} (10, 20, 30, 40)")
        if reserved:
            raise SchemaError("Event.reserved: must be 0")
        if math.isinf(t_sim):
            raise SchemaError("Event.t_sim: infinite")
        _finite("Event.t_wall", t_wall)
        return cls(source, t_sim, level, code, _text("Event", "text", body, _EVENT.size, L), t_wall)


# ------------------------------------------------------------------ Metrics

_METRICS = struct.Struct("<QhH9d")  # 84 bytes


@dataclass(slots=True)
class Metrics(Decodes):
    """Formation metrics at t_sim (the rehearsal monitor's grid). NaN: not computable."""

    TYPE: ClassVar[MsgType] = MsgType.METRICS
    t_sim: float
    bearing_error: float = math.nan
    distance_error: float = math.nan
    cost: float = math.nan
    shape_error: float = math.nan
    scale: float = math.nan
    centroid: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    n_reporting: int = 0
    worst_agent: int = -1
    seq: int = 0

    def encode(self) -> bytes:
        body = _METRICS.pack(self.seq, self.worst_agent, self.n_reporting, self.t_sim, self.bearing_error,
                             self.distance_error, self.cost, self.shape_error, self.scale, *_t3(self.centroid))
        return _pack_header(7, _METRICS.size) + body

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Metrics":
        if len(body) != _METRICS.size:
            raise SchemaError(f"Metrics: body is {len(body)} bytes, expected {_METRICS.size}", reason="length")
        seq, worst, n_rep, *f = _METRICS.unpack_from(body, 0)
        _check_id("Metrics.worst_agent", worst, n, lo=-1)
        if n is not None and n_rep > n:
            raise SchemaError(f"Metrics.n_reporting: {n_rep} > n = {n}")
        _finite("Metrics.t_sim", f[0])
        _not_inf("Metrics", f)
        return cls(t_sim=f[0], bearing_error=f[1], distance_error=f[2], cost=f[3], shape_error=f[4], scale=f[5],
                   centroid=np.array(f[6:9]), n_reporting=n_rep, worst_agent=worst, seq=seq)


# ------------------------------------------------------------------ Formation

_FORM = struct.Struct("<HHHBB")  # 8 bytes


@dataclass(slots=True)
class Formation(Decodes):
    """The target formation (queryable `formation` reply): p_target (n,3) NED m, q_target (n,4)
    w,x,y,z body FRD -> NED, bearing_edges (m,2), distance_edges (k,2), bearing_targets (m,3)
    unit body of i, distance_targets (k,) m, the scenario name and control law."""

    TYPE: ClassVar[MsgType] = MsgType.FORMATION
    name: str
    law: str
    p_target: np.ndarray
    q_target: np.ndarray
    bearing_edges: np.ndarray
    distance_edges: np.ndarray
    bearing_targets: np.ndarray
    distance_targets: np.ndarray

    @property
    def n(self) -> int:
        return int(self.p_target.shape[0])

    @classmethod
    def from_scenario(cls, sc) -> "Formation":
        from controllers import so3

        return cls(name=sc.name, law=sc.control.law, p_target=np.asarray(sc.p_target, dtype=float),
                   q_target=so3.matrix_to_quat_wxyz(sc.R_target), bearing_edges=np.asarray(sc.bearing_edges),
                   distance_edges=np.asarray(sc.distance_edges).reshape(-1, 2),
                   bearing_targets=np.asarray(sc.bearing_targets, dtype=float),
                   distance_targets=np.asarray(sc.distance_targets, dtype=float))

    def encode(self) -> bytes:
        name, law = _enc_text(self.name, 255), _enc_text(self.law, 255)
        n, m, k = len(self.p_target), len(self.bearing_edges), len(self.distance_edges)
        parts = [
            _FORM.pack(n, m, k, len(name), len(law)),
            _f64(self.p_target, (n, 3)).tobytes(), _f64(self.q_target, (n, 4)).tobytes(),
            _f64(self.bearing_targets, (m, 3)).tobytes(), _f64(self.distance_targets, (k,)).tobytes(),
            np.asarray(self.bearing_edges).reshape(m, 2).astype("<u2").tobytes(),
            np.asarray(self.distance_edges).reshape(k, 2).astype("<u2").tobytes(), name, law,
        ]
        body = b"".join(parts)
        return _pack_header(8, len(body)) + body

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Formation":
        if len(body) < _FORM.size:
            raise SchemaError(f"Formation: body truncated ({len(body)} bytes < {_FORM.size})", reason="length")
        nn, m, k, la, lb = _FORM.unpack_from(body, 0)
        nf = 7 * nn + 3 * m + k
        need = _FORM.size + 8 * nf + 4 * (m + k) + la + lb
        if len(body) != need:
            raise SchemaError(f"Formation: counts n={nn} m={m} k={k} need {need} body bytes, got {len(body)}", reason="length")
        if nn < 1:
            raise SchemaError("Formation.n: must be >= 1")
        if n is not None and nn != n:
            raise SchemaError(f"Formation.n: {nn} agents, expected {n}")
        f = np.frombuffer(body, "<f8", nf, _FORM.size).astype(np.float64)
        off = _FORM.size + 8 * nf
        edges = np.frombuffer(body, "<u2", 2 * (m + k), off).astype(np.int64)
        off += 4 * (m + k)
        name = _text("Formation", "name", body, off, la)
        law = _text("Formation", "law", body, off + la, lb)
        p = f[:3 * nn].reshape(nn, 3)
        q = f[3 * nn:7 * nn].reshape(nn, 4)
        bt = f[7 * nn:7 * nn + 3 * m].reshape(m, 3)
        dt = f[7 * nn + 3 * m:]
        be = edges[:2 * m].reshape(m, 2)
        de = edges[2 * m:].reshape(k, 2)
        _check_finite_arr("Formation.p_target", p)
        _check_finite_arr("Formation.q_target", q)
        if np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) > UNIT_TOL:
            raise SchemaError("Formation.q_target: quaternion not unit length")
        _check_unit_rows("Formation.bearing_targets", bt)
        _check_finite_arr("Formation.distance_targets", dt)
        if k and float(dt.min()) <= 0.0:
            raise SchemaError("Formation.distance_targets: must be > 0")
        for key, e in (("bearing_edges", be), ("distance_edges", de)):
            if len(e) and (int(e.max()) >= nn or np.any(e[:, 0] == e[:, 1])):
                raise SchemaError(f"Formation.{key}: agent id out of range 0..{nn - 1} or self-loop")
        return cls(name, law, p, q, be, de, bt, dt)
