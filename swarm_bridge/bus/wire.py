"""The bus schema's framing and field checks: the 8-byte header, payload access, and the validators
every message's decode runs (one-line SchemaError naming the field).
"""

from __future__ import annotations

import math
import struct

import numpy as np

from .codes import MAGIC, MsgType, SCHEMA_VERSION, SchemaError, UNIT_TOL


# ------------------------------------------------------------------ header

_HEADER = struct.Struct("<2sBBI")
_TYPES = {int(t): t for t in MsgType}
HEADER_SIZE = _HEADER.size  # 8


def _pack_header(msg_type: int, body_len: int) -> bytes:
    return _HEADER.pack(MAGIC, SCHEMA_VERSION, msg_type, body_len)


def _as_buffer(buf) -> bytes | bytearray | memoryview:
    if isinstance(buf, (bytes, bytearray, memoryview)):
        return buf
    to_bytes = getattr(buf, "to_bytes", None)  # zenoh.ZBytes
    if to_bytes is not None:
        return to_bytes()
    raise SchemaError(f"payload: expected bytes, got {type(buf).__name__}", reason="type")


def peek_type(buf) -> MsgType:
    """Validate the header (magic, version, type, length) and return the message type."""
    buf = _as_buffer(buf)
    if len(buf) < HEADER_SIZE:
        raise SchemaError(f"header: truncated payload ({len(buf)} bytes < {HEADER_SIZE})", reason="length")
    magic, version, msg_type, body_len = _HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise SchemaError(f"header.magic: expected {MAGIC!r}, got {bytes(magic)!r}", reason="magic")
    if version != SCHEMA_VERSION:
        raise SchemaError(f"header.version: unsupported schema version {version} (this build speaks {SCHEMA_VERSION})", reason="version")
    if HEADER_SIZE + body_len != len(buf):
        raise SchemaError(f"header.body_len: says {body_len} bytes, payload has {len(buf) - HEADER_SIZE}", reason="length")
    t = _TYPES.get(msg_type)
    if t is None:
        raise SchemaError(f"header.msg_type: unknown message type {msg_type}", reason="type")
    return t


def _body(buf, cls) -> memoryview:
    """Check the header for `cls` and return a memoryview of the body."""
    buf = _as_buffer(buf)
    t = peek_type(buf)
    if t != cls.TYPE:
        raise SchemaError(f"{cls.TYPE.name.title()}: payload is a {t.name.title()} message", reason="type")
    return memoryview(buf)[HEADER_SIZE:]


class Decodes:
    """A message's `Cls.decode(buf, n=None)`: the header checked for `Cls`, then the class's
    `_decode_body(body, n)` (which `schema.decode` calls directly once it has read the type)."""

    __slots__ = ()

    @classmethod
    def decode(cls, buf, n: int | None = None):
        return cls._decode_body(_body(buf, cls), n)


# ------------------------------------------------------------------ validation helpers

def _finite(name: str, *vals: float) -> None:
    for v in vals:
        if not math.isfinite(v):
            raise SchemaError(f"{name}: not finite ({v})")


def _not_inf(name: str, vals) -> None:
    for v in vals:
        if math.isinf(v):
            raise SchemaError(f"{name}: infinite")


def _unit_q(name: str, q: tuple, allow_nan: bool = False) -> None:
    if allow_nan and all(math.isnan(x) for x in q):
        return
    _finite(name, *q)
    nrm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(nrm - 1.0) > UNIT_TOL:
        raise SchemaError(f"{name}: quaternion not unit length (|q| = {nrm:.9g})")


def _check_id(name: str, i: int, n: int | None, lo: int = 0) -> None:
    if i < lo or (n is not None and i >= n):
        hi = "" if n is None else f"..{n - 1}"
        raise SchemaError(f"{name}: agent id {i} out of range {lo}{hi}")


def _check_finite_arr(name: str, a: np.ndarray) -> None:
    if not np.isfinite(a).all():
        raise SchemaError(f"{name}: not finite")


def _check_unit_rows(name: str, b: np.ndarray) -> None:
    """b (k, 3): finite, every row unit length (the test of `_check_unit_flat`)."""
    _check_finite_arr(name, b)
    _check_unit_flat(name, b.ravel().tolist(), b.shape[0])


def _text(cls_name: str, field_name: str, body: memoryview, offset: int, length: int) -> str:
    try:
        return bytes(body[offset:offset + length]).decode("utf-8")
    except UnicodeDecodeError:
        raise SchemaError(f"{cls_name}.{field_name}: not valid utf-8") from None


def _enc_text(s: str, limit: int) -> bytes:
    b = s.encode("utf-8")
    if len(b) > limit:  # cut on a character boundary
        b = b[:limit].decode("utf-8", "ignore").encode("utf-8")
    return b


def _f64(a, shape) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).reshape(shape)


def _check_id_list(name: str, ids: tuple | list, n: int | None, self_id: int) -> None:
    if not ids:
        return
    if n is not None and max(ids) >= n:
        raise SchemaError(f"{name}: agent id {max(ids)} out of range 0..{n - 1}")
    s = set(ids)
    if len(s) != len(ids):
        raise SchemaError(f"{name}: duplicate agent ids")
    if self_id in s:
        raise SchemaError(f"{name}: entry refers to the sender itself ({self_id})")


_STRUCT_CACHE_MAX = 256  # counts from the wire: cache the small ones, build larger ones per call
_COLUMNS: dict[tuple[int, int, int], struct.Struct] = {}


def _columns(k: int, f64_per_entry: int, u16_per_entry: int) -> struct.Struct:
    """The struct of k entries' columns, stored column by column: f64_per_entry * k doubles,
    then u16_per_entry * k u16 (one unpack for a message's whole entry list)."""
    key = (k, f64_per_entry, u16_per_entry)
    s = _COLUMNS.get(key)
    if s is None:
        s = struct.Struct(f"<{f64_per_entry * k}d{u16_per_entry * k}H")
        if k <= _STRUCT_CACHE_MAX:
            _COLUMNS[key] = s
    return s


def _all_finite(v: tuple) -> bool:
    s = sum(v)  # NaN or inf poisons the sum; an overflow of finite values is re-checked
    return s - s == 0.0 or all(map(math.isfinite, v))


_UNIT2_LO, _UNIT2_HI = 1.0 - 2.0 * UNIT_TOL, 1.0 + 2.0 * UNIT_TOL  # |b|^2 bounds


def _check_unit_flat(name: str, v: tuple | list, rows: int) -> None:
    """v: 3 * rows finite floats, row-major (x, y, z): every row unit length within UNIT_TOL
    (|b|^2 - 1 ~ 2 (|b| - 1))."""
    it = iter(v[:3 * rows] if len(v) > 3 * rows else v)
    for x, y, z in zip(it, it, it):
        if not _UNIT2_LO <= x * x + y * y + z * z <= _UNIT2_HI:
            break
    else:
        return
    for k in range(rows):  # name the first row that is not unit
        x, y, z = v[3 * k:3 * k + 3]
        nrm2 = x * x + y * y + z * z
        if not _UNIT2_LO <= nrm2 <= _UNIT2_HI:
            raise SchemaError(f"{name}[{k}]: not unit length (|b|^2 = {nrm2:.9g})")


def _check_count(name: str, body: memoryview, need: int, count: int) -> None:
    if len(body) != need:
        raise SchemaError(f"{name}.count: {count} entries need {need} body bytes, got {len(body)}", reason="length")


def _u16(a, k: int) -> bytes:
    return np.asarray(a).astype("<u2", copy=False).reshape(k).tobytes()


def _t3(a) -> tuple:
    return (float(a[0]), float(a[1]), float(a[2]))
