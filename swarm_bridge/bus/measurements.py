"""The measurement messages: Clock (the sim clock), Camera (body-frame bearings) and Range.

Layouts: swarm_bridge/bus/schema.py's docstring and docs/bus.md.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .codes import MsgType, SchemaError
from .wire import (
    Decodes, _HEADER,
    _all_finite, _check_count, _check_id, _check_id_list, _check_unit_flat, _columns, _f64, _finite,
    _pack_header, _u16, _unit_q)


# ------------------------------------------------------------------ Clock

_CLOCK = struct.Struct("<Qddd")


@dataclass(slots=True)
class Clock(Decodes):
    """The sim clock. t_sim [s, sim], t_wall [s, unix] at publish, speedup [sim s / wall s]."""

    TYPE: ClassVar[MsgType] = MsgType.CLOCK
    t_sim: float
    speedup: float = 1.0
    seq: int = 0
    t_wall: float = 0.0

    def encode(self) -> bytes:
        return _pack_header(1, _CLOCK.size) + _CLOCK.pack(self.seq, self.t_sim, self.t_wall, self.speedup)

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Clock":
        if len(body) != _CLOCK.size:
            raise SchemaError(f"Clock: body is {len(body)} bytes, expected {_CLOCK.size}", reason="length")
        seq, t_sim, t_wall, speedup = _CLOCK.unpack_from(body, 0)
        _finite("Clock.t_sim", t_sim)
        _finite("Clock.t_wall", t_wall)
        _finite("Clock.speedup", speedup)
        if speedup <= 0.0:
            raise SchemaError(f"Clock.speedup: must be > 0, got {speedup}")
        return cls(t_sim=t_sim, speedup=speedup, seq=seq, t_wall=t_wall)


# ------------------------------------------------------------------ Camera and Range

_MEAS = struct.Struct("<HHQdd")  # 28 bytes
_QUAT = struct.Struct("<4d")
_CAMERA_EXT = _QUAT.size  # the optional q_ned_body after Camera's columns
CAMERA_PAIR_BYTES = 3 * 8 + 8 + 2  # per entry: b (3 f64), std (f64), id (u16)
RANGE_PAIR_BYTES = 8 + 8 + 2  # per entry: r (f64), std (f64), id (u16)

# The same Camera / Range layout split where a publisher stamps t_wall_pub right before the put
# (the SITL's and the ground station's sensors build many payloads at once; tests/test_sensors.py
# checks the bytes against encode()):
#   MEAS_PREFIX: header (magic, version, type, body_len) + agent u16, k u16, seq u64, t_sim f64
#   T_WALL: t_wall_pub f64
#   columns: Camera b (k, 3) f64, std (k,) f64, ids (k,) u16[, q_ned_body 4 f64];
#            Range r (k,) f64, std (k,) f64, ids (k,) u16
MEAS_PREFIX = struct.Struct(_HEADER.format + _MEAS.format[1:-1])
T_WALL = struct.Struct("<d")
MEAS_BODY = _MEAS.size  # body bytes before the columns


def _dec_meas_head(name: str, body: memoryview, n: int | None):
    if len(body) < _MEAS.size:
        raise SchemaError(f"{name}: body truncated ({len(body)} bytes < {_MEAS.size})", reason="length")
    agent, count, seq, t_sim, t_wall_pub = _MEAS.unpack_from(body, 0)
    _check_id(f"{name}.agent", agent, n)
    if not (math.isfinite(t_sim) and math.isfinite(t_wall_pub)):
        raise SchemaError(f"{name}.t_sim/t_wall_pub: not finite")
    return agent, count, seq, t_sim, t_wall_pub


@dataclass(slots=True)
class Camera(Decodes):
    """Agent `agent`'s camera at t_sim: ids (k,) observed agents j, b_body (k, 3) unit
    b_ij = R_i^T (p_i - p_j)/|p_i - p_j| in body FRD of i, std_rad (k,) angular 1-sigma;
    q_ned_body (4,) w,x,y,z: i's attitude R_i at the exposure, or None when the pipeline does
    not know it (the optional extension)."""

    TYPE: ClassVar[MsgType] = MsgType.CAMERA
    agent: int
    seq: int
    t_sim: float
    t_wall_pub: float
    ids: np.ndarray
    b_body: np.ndarray
    std_rad: np.ndarray
    q_ned_body: np.ndarray | None = None

    def encode(self) -> bytes:
        k = len(self.ids)
        q = b"" if self.q_ned_body is None else _f64(self.q_ned_body, (4,)).tobytes()
        return b"".join((
            _pack_header(2, _MEAS.size + CAMERA_PAIR_BYTES * k + len(q)), _MEAS.pack(self.agent, k, self.seq, self.t_sim, self.t_wall_pub),
            _f64(self.b_body, (k, 3)).tobytes(), _f64(self.std_rad, (k,)).tobytes(), _u16(self.ids, k), q))

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Camera":
        agent, k, seq, t_sim, t_wall_pub = _dec_meas_head("Camera", body, n)
        q = None
        end = _MEAS.size + CAMERA_PAIR_BYTES * k
        if len(body) == end + _CAMERA_EXT:
            qt = _QUAT.unpack_from(body, end)
            _unit_q("Camera.q_ned_body", qt)
            q = np.array(qt)
            body = body[:end]
        _check_count("Camera", body, end, k)
        if k:
            v = _columns(k, 4, 1).unpack_from(body, _MEAS.size)  # b (k*3), std (k), ids (k)
            fv = v[:4 * k]
            if not _all_finite(fv):
                raise SchemaError("Camera.b/std: not finite")
            _check_unit_flat("Camera.b", fv, k)
            if min(v[3 * k:4 * k]) < 0.0:
                raise SchemaError("Camera.std: negative")
            _check_id_list("Camera.id", v[4 * k:], n, agent)
        f = np.frombuffer(body, "<f8", 4 * k, _MEAS.size).copy()
        ids = np.frombuffer(body, "<u2", k, _MEAS.size + 32 * k).astype(np.int64)
        return cls(agent, seq, t_sim, t_wall_pub, ids, f[:3 * k].reshape(k, 3), f[3 * k:], q)


@dataclass(slots=True)
class Range(Decodes):
    """Agent i's range sensor at t_sim: ids (k,), r_m (k,) metres, std_m (k,) 1-sigma metres."""

    TYPE: ClassVar[MsgType] = MsgType.RANGE
    agent: int
    seq: int
    t_sim: float
    t_wall_pub: float
    ids: np.ndarray
    r_m: np.ndarray
    std_m: np.ndarray

    def encode(self) -> bytes:
        k = len(self.ids)
        return b"".join((
            _pack_header(3, _MEAS.size + RANGE_PAIR_BYTES * k), _MEAS.pack(self.agent, k, self.seq, self.t_sim, self.t_wall_pub),
            _f64(self.r_m, (k,)).tobytes(), _f64(self.std_m, (k,)).tobytes(), _u16(self.ids, k)))

    @classmethod
    def _decode_body(cls, body: memoryview, n: int | None) -> "Range":
        agent, k, seq, t_sim, t_wall_pub = _dec_meas_head("Range", body, n)
        _check_count("Range", body, _MEAS.size + RANGE_PAIR_BYTES * k, k)
        if k:
            v = _columns(k, 2, 1).unpack_from(body, _MEAS.size)  # r (k), std (k), ids (k)
            fv = v[:2 * k]
            if not _all_finite(fv):
                raise SchemaError("Range.r/std: not finite")
            if min(v[:k]) <= 0.0:
                raise SchemaError("Range.r: must be > 0")
            if min(v[k:2 * k]) < 0.0:
                raise SchemaError("Range.std: negative")
            _check_id_list("Range.id", v[2 * k:], n, agent)
        f = np.frombuffer(body, "<f8", 2 * k, _MEAS.size).copy()
        ids = np.frombuffer(body, "<u2", k, _MEAS.size + 16 * k).astype(np.int64)
        return cls(agent, seq, t_sim, t_wall_pub, ids, f[:k], f[k:])
