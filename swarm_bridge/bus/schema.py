"""Bus message schema: versioned, compact, little-endian binary, validated on receipt.

Every payload is a fixed 8-byte header followed by a body of exactly `body_len` bytes:

    offset type  field     meaning
    0      2s    magic     b"SB"
    2      u8    version   SCHEMA_VERSION (1); any other value is rejected
    3      u8    msg_type  1 Clock, 2 Camera, 3 Range, 4 Share, 5 State, 6 Event, 7 Metrics, 8 Formation
    4      u32   body_len  bytes after the header; the payload length must be exactly 8 + body_len

Offsets below are from the start of the body (add 8 for the payload). All integers unsigned
unless marked i; f64 are IEEE doubles (encode/decode is bit-exact). "NaN ok" marks fields where
NaN means "not known / not measured"; every other float must be finite. Entry lists are a count
in the fixed part followed by the entries stored column by column (all f64 columns first, then
the u16 columns; k = count), so a decoder reads each column with one array view.

Clock (1), 32 bytes: the SITL sim clock.
    0  u64 seq          -            publish counter
    8  f64 t_sim        s            sim time
    16 f64 t_wall       s (unix)     wall time at publish
    24 f64 speedup      -            sim seconds per wall second (> 0)

Camera (2), 28 + 34 k (+ 32) bytes: what agent `agent`'s camera measured at t_sim.
    0  u16 agent        -            observer id i
    2  u16 count        -            k entries
    4  u64 seq          -
    12 f64 t_sim        s            measurement (exposure) time, sim clock
    20 f64 t_wall_pub   s (unix)     wall time at publish (latency accounting)
    28      k*3 f64 b   unit, body FRD of i   b_ij = R_i^T (p_i - p_j) / |p_i - p_j| (points j -> i),
                                     |b| = 1 +- 1e-6, row-major (b_x, b_y, b_z) per entry
    28+24k  k f64 std   rad          1-sigma angular noise (>= 0)
    28+32k  k u16 id    -            observed agent j (!= i, no duplicates, < n)
  extension (optional; present when body_len = 28 + 34k + 32, appended like a MAVLink 2
  extension field so a pipeline without it stays valid):
    28+34k  4f64 q_ned_body unit (w,x,y,z)  attitude of i at the exposure, body FRD -> NED,
                                     |q| = 1 +- 1e-6 (the frame the bearings are expressed in:
                                     what MAVLink's CAMERA_IMAGE_CAPTURED.q carries)

Range (3), 28 + 18 k bytes: what agent i's range sensor measured. Fixed part as Camera, then
    28      k f64 r     m            |p_i - p_j| (> 0)
    28+8k   k f64 std   m            1-sigma (>= 0)
    28+16k  k u16 id    -            agent j

Share (4), 60 + 68 k bytes: what agent j sends its neighbours for their head terms.
    0  u16 agent        -            sender j
    2  u16 count        -            k entries (one per out-edge (j, k) measured this cycle)
    4  u64 seq          -
    12 f64 t_sim        s            sim time at publish
    20 f64 t_meas       s            sim time of the measurements used
    28 4f64 q_ned_body  unit (w,x,y,z)  attitude of j, body FRD -> NED, |q| = 1 +- 1e-6
    60      k*3 f64 b      unit, body FRD of j   b_jk as measured by j
    60+24k  k*3 f64 bstar  unit, body FRD of j   b*_jk (target)
    60+48k  k f64 r        m         r_jk measured by j (NaN ok: no range), > 0
    60+56k  k f64 dstar    m         d*_jk if flags & 2 (required), else NaN ok; > 0
    60+64k  k u16 id       -         agent k (!= j, no duplicates, < n)
    60+66k  k u16 flags    bits      1 = (j,k) in E_B, 2 = (j,k) in E_D; nonzero, no other bits

State (5), 256 + L bytes: agent i's state for recording and monitoring.
    0  u16 agent        -
    2  u8  control_mode -            0 unknown, 1 rigid-body, 2 multirotor
    3  u8  L            -            length of flight_mode text
    4  u32 flags        bits         STATE_* below (no other bits)
    8  u64 seq
    16 u64 setpoints_sent
    24 u64 rejected     -            bus payloads dropped by schema validation
    32 u64 stale        -            control ticks held because measurements were stale
    40 u64 dropped      -            expected measurements missing (dropout, fov)
    48 f64 t_sim        s
    56 f64 t_wall       s (unix)
    64 f64 t_meas       s            sim time of the newest measurement used (NaN ok)
    72 3f64 p_ned       m, NED       autopilot position (NaN ok)
    96 4f64 q_ned_body  (w,x,y,z)    autopilot attitude, body FRD -> NED (unit or all NaN)
    128 3f64 v_body_cmd m/s, body FRD  law output after limits (NaN ok)
    152 3f64 w_body_cmd rad/s, body FRD (NaN ok)
    176 3f64 sp_v_ned   m/s, NED     velocity setpoint as sent (NaN ok)
    200 f64 sp_yaw_rate rad/s        earth-frame yaw rate as sent (NaN ok)
    208 3f64 sp_body_rates rad/s, body FRD  as sent (NaN ok)
    232 f64 max_bearing_error  -     max over own edges |b_ij - b*_ij| (NaN ok)
    240 f64 loop_latency s (wall)    setpoint send wall time - t_wall_pub of newest camera msg (NaN ok)
    248 f64 loop_period  s (wall)    last control period (NaN ok)
    256 L bytes flight_mode  utf-8   autopilot mode text, e.g. "OFFBOARD", "GUIDED"

Event (6), 24 + L bytes:
    0  i16 source       -            agent id, or SOURCE_SITL -1, SOURCE_REHEARSAL -2, SOURCE_RECORDER -3,
                                     SOURCE_SENSORS -4
    2  u8  level        -            10 debug, 20 info, 30 warning, 40 error
    3  u8  reserved     -            0
    4  u16 code         -            EventCode (any u16 accepted; names for the known ones)
    6  u16 L            -            text length
    8  f64 t_sim        s            NaN ok (source without a sim clock)
    16 f64 t_wall       s (unix)
    24 L bytes text     utf-8

Metrics (7), 84 bytes: the rehearsal monitor's formation metrics on its sim-time grid.
    0  u64 seq
    8  i16 worst_agent  -            agent with the largest bearing error, -1 none
    10 u16 n_reporting  -            agents whose state was fresh
    12 f64 t_sim        s
    20 f64 bearing_error  -          NaN ok (same for the rest of this message)
    28 f64 distance_error m
    36 f64 cost
    44 f64 shape_error
    52 f64 scale
    60 3f64 centroid    m, NED

Formation (8), 8 + 8 (7n + 3m + k) + 4 (m + k) + La + Lb bytes: the target (queryable reply).
    0  u16 n, 2 u16 m (bearing edges), 4 u16 k (distance edges), 6 u8 La (name), 7 u8 Lb (law)
    8  n*3 f64 p_target (m, NED), n*4 f64 q_target (w,x,y,z body FRD -> NED, unit),
       m*3 f64 bearing_targets (unit, body of i), k f64 distance_targets (m, > 0),
       m*2 u16 bearing_edges (i, j), k*2 u16 distance_edges, La bytes name, Lb bytes law (utf-8)

Pose (9), 112 bytes: a vehicle's pose in the shared NED frame (ground-station sensors).
    0  u16 agent, 2 u16 flags (1 STALE, 2 EXTRAPOLATED), 4 u32 reserved (0), 8 u64 seq
    16 f64 t_sim        s            bus clock: the pose's time
    24 f64 t_wall       s (unix)     publish time
    32 3f64 p_ned       m, shared NED
    56 4f64 q_ned_body  (w,x,y,z)    body FRD -> shared NED (unit)
    88 3f64 v_ned       m/s, shared NED

API: each message is a dataclass with `.encode() -> bytes` and `Cls.decode(buf, n=None)`;
`decode(buf, n=None)` dispatches on msg_type. `n` (when known) bounds every agent id. Decoding
raises SchemaError (one line naming the message and field) on anything malformed; encoding
assumes well-formed input (shapes are checked by numpy/struct, values are not).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar, Union

import numpy as np

__all__ = [
    "SCHEMA_VERSION", "MAGIC", "SchemaError", "MsgType", "EventCode", "Level",
    "Clock", "Camera", "Range", "Share", "State", "Event", "Metrics", "Formation", "Pose",
    "POSE_STALE", "POSE_EXTRAPOLATED", "SOURCE_SENSORS",
    "Message", "decode", "peek_type",
    "EDGE_BEARING", "EDGE_DISTANCE",
    "STATE_HOLD", "STATE_STALE", "STATE_HEARTBEAT_LOST", "STATE_MIN_SEPARATION", "STATE_GEOFENCE",
    "STATE_SATURATED", "STATE_OFFBOARD", "STATE_ARMED", "STATE_STOPPING", "STATE_FLAG_NAMES",
    "STATE_AIRBORNE", "STATE_PREFLIGHT", "STATE_TAKEOFF", "STATE_WAIT_SWARM", "STATE_FORMATION", "STATE_LANDING",
    "STATE_LANDED", "STATE_FLIGHT_FAILED", "STATE_PHASES",
    "MODE_UNKNOWN", "MODE_RIGID_BODY", "MODE_MULTIROTOR",
    "SOURCE_SITL", "SOURCE_REHEARSAL", "SOURCE_RECORDER",
]

SCHEMA_VERSION = 1
MAGIC = b"SB"
UNIT_TOL = 1e-6  # |b| and |q| must be 1 within this

EDGE_BEARING = 1
EDGE_DISTANCE = 2

STATE_HOLD = 1 << 0
STATE_STALE = 1 << 1
STATE_HEARTBEAT_LOST = 1 << 2
STATE_MIN_SEPARATION = 1 << 3
STATE_GEOFENCE = 1 << 4
STATE_SATURATED = 1 << 5
STATE_OFFBOARD = 1 << 6
STATE_ARMED = 1 << 7
STATE_STOPPING = 1 << 8
# a whole flight (swarm_bridge.flight): AIRBORNE from the autopilot's landed state; one phase bit
# at a time (none: the in-air start without a mission); FLIGHT_FAILED with LANDING or LANDED when
# the vehicle gave up on its own (lost estimate, refused command, timeout)
STATE_AIRBORNE = 1 << 9
STATE_PREFLIGHT = 1 << 10
STATE_TAKEOFF = 1 << 11
STATE_WAIT_SWARM = 1 << 12
STATE_FORMATION = 1 << 13
STATE_LANDING = 1 << 14
STATE_LANDED = 1 << 15
STATE_FLIGHT_FAILED = 1 << 16
STATE_PHASES = STATE_PREFLIGHT | STATE_TAKEOFF | STATE_WAIT_SWARM | STATE_FORMATION | STATE_LANDING | STATE_LANDED
STATE_FLAG_NAMES = {
    STATE_HOLD: "HOLD", STATE_STALE: "STALE", STATE_HEARTBEAT_LOST: "HEARTBEAT_LOST",
    STATE_MIN_SEPARATION: "MIN_SEPARATION", STATE_GEOFENCE: "GEOFENCE", STATE_SATURATED: "SATURATED",
    STATE_OFFBOARD: "OFFBOARD", STATE_ARMED: "ARMED", STATE_STOPPING: "STOPPING",
    STATE_AIRBORNE: "AIRBORNE", STATE_PREFLIGHT: "PREFLIGHT", STATE_TAKEOFF: "TAKEOFF",
    STATE_WAIT_SWARM: "WAIT_SWARM", STATE_FORMATION: "FORMATION", STATE_LANDING: "LANDING",
    STATE_LANDED: "LANDED", STATE_FLIGHT_FAILED: "FLIGHT_FAILED",
}
_STATE_FLAGS_ALL = sum(STATE_FLAG_NAMES)

MODE_UNKNOWN, MODE_RIGID_BODY, MODE_MULTIROTOR = 0, 1, 2

SOURCE_SITL, SOURCE_REHEARSAL, SOURCE_RECORDER, SOURCE_SENSORS = -1, -2, -3, -4


class SchemaError(ValueError):
    """A payload does not decode. str(err) is one line: `<Message>.<field>: <problem>`.

    `reason` classifies it for counters: "length" (truncated, too long, counts disagreeing with
    the size), "magic", "version", "type" (unknown or unexpected message type), "invalid" (a
    field's value: non-finite, not unit, id out of range, ...).
    """

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


class MsgType(enum.IntEnum):
    CLOCK = 1
    CAMERA = 2
    RANGE = 3
    SHARE = 4
    STATE = 5
    EVENT = 6
    METRICS = 7
    FORMATION = 8
    POSE = 9


class Level(enum.IntEnum):
    DEBUG = 10
    INFO = 20
    WARNING = 30
    ERROR = 40


class EventCode(enum.IntEnum):
    """Known event codes (Event.code accepts any u16; these are the ones the project emits)."""

    GENERIC = 0
    STARTED = 1
    READY = 2
    STOPPING = 3
    STOPPED = 4
    HOLD = 10
    STALE = 11
    RESUMED = 12
    HEARTBEAT_LOST = 13
    MIN_SEPARATION = 14
    GEOFENCE = 15
    SATURATED = 16
    MODE_CHANGE = 17
    ARMED = 18
    DISARMED = 19
    REJECTED_PAYLOAD = 20
    PEER_LOST = 30
    PEER_JOINED = 31
    SITL_LOST = 32
    CONVERGED = 40
    # a whole flight: one event when each phase begins (text: what it waits for / did)
    PHASE_PREFLIGHT = 50
    PHASE_ARM = 51
    PHASE_TAKEOFF = 52
    PHASE_WAIT_SWARM = 53
    PHASE_FORMATION = 54
    PHASE_LANDING = 55
    PHASE_LANDED = 56
    FLIGHT_FAILED = 57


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
        raise SchemaError(f"{cls.__name__}: payload is a {t.name.title()} message", reason="type")
    return memoryview(buf)[HEADER_SIZE:]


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


# ------------------------------------------------------------------ Clock

_CLOCK = struct.Struct("<Qddd")


@dataclass(slots=True)
class Clock:
    """The sim clock. t_sim [s, sim], t_wall [s, unix] at publish, speedup [sim s / wall s]."""

    TYPE: ClassVar[MsgType] = MsgType.CLOCK
    t_sim: float
    speedup: float = 1.0
    seq: int = 0
    t_wall: float = 0.0

    def encode(self) -> bytes:
        return _pack_header(1, _CLOCK.size) + _CLOCK.pack(self.seq, self.t_sim, self.t_wall, self.speedup)

    @classmethod
    def decode(cls, buf, n: int | None = None) -> "Clock":
        body = _body(buf, cls)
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


def _dec_meas_head(name: str, body: memoryview, n: int | None):
    if len(body) < _MEAS.size:
        raise SchemaError(f"{name}: body truncated ({len(body)} bytes < {_MEAS.size})", reason="length")
    agent, count, seq, t_sim, t_wall_pub = _MEAS.unpack_from(body, 0)
    _check_id(f"{name}.agent", agent, n)
    if not (math.isfinite(t_sim) and math.isfinite(t_wall_pub)):
        raise SchemaError(f"{name}.t_sim/t_wall_pub: not finite")
    return agent, count, seq, t_sim, t_wall_pub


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


_F64S: dict[int, struct.Struct] = {}
_U16S: dict[int, struct.Struct] = {}


_STRUCT_CACHE_MAX = 256  # counts from the wire: cache the small ones, build larger ones per call


def _structs(cache: dict, code: str, count: int) -> struct.Struct:
    s = cache.get(count)
    if s is None:
        s = struct.Struct(f"<{count}{code}")
        if count <= _STRUCT_CACHE_MAX:
            cache[count] = s
    return s


def _f64s(body: memoryview, offset: int, count: int) -> tuple:
    """`count` f64 at body[offset:] as Python floats: the validators below run on these,
    because numpy's per-call cost dominates at k <= 10 entries."""
    return _structs(_F64S, "d", count).unpack_from(body, offset)


def _u16s(body: memoryview, offset: int, count: int) -> tuple:
    return _structs(_U16S, "H", count).unpack_from(body, offset)


def _all_finite(v: tuple) -> bool:
    s = sum(v)  # NaN or inf poisons the sum; an overflow of finite values is re-checked
    return s - s == 0.0 or all(map(math.isfinite, v))


def _check_unit_flat(name: str, v: tuple | list, rows: int) -> None:
    """v: 3 * rows finite floats, row-major (x, y, z): every row unit length within UNIT_TOL
    (|b|^2 - 1 ~ 2 (|b| - 1))."""
    tol2 = 2.0 * UNIT_TOL
    for k in range(rows):
        x, y, z = v[3 * k:3 * k + 3]
        nrm2 = x * x + y * y + z * z
        if not -tol2 <= nrm2 - 1.0 <= tol2:
            raise SchemaError(f"{name}[{k}]: not unit length (|b|^2 = {nrm2:.9g})")


def _check_count(name: str, body: memoryview, need: int, count: int) -> None:
    if len(body) != need:
        raise SchemaError(f"{name}.count: {count} entries need {need} body bytes, got {len(body)}", reason="length")


def _u16(a, k: int) -> bytes:
    return np.asarray(a).astype("<u2", copy=False).reshape(k).tobytes()


@dataclass(slots=True)
class Camera:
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
            _pack_header(2, _MEAS.size + 34 * k + len(q)), _MEAS.pack(self.agent, k, self.seq, self.t_sim, self.t_wall_pub),
            _f64(self.b_body, (k, 3)).tobytes(), _f64(self.std_rad, (k,)).tobytes(), _u16(self.ids, k), q))

    @classmethod
    def decode(cls, buf, n: int | None = None) -> "Camera":
        body = _body(buf, cls)
        agent, k, seq, t_sim, t_wall_pub = _dec_meas_head("Camera", body, n)
        q = None
        end = _MEAS.size + 34 * k
        if len(body) == end + _CAMERA_EXT:
            qt = _QUAT.unpack_from(body, end)
            _unit_q("Camera.q_ned_body", qt)
            q = np.array(qt)
            body = body[:end]
        _check_count("Camera", body, end, k)
        v = _f64s(body, _MEAS.size, 4 * k)  # b (k*3), std (k)
        if not _all_finite(v):
            raise SchemaError("Camera.b/std: not finite")
        _check_unit_flat("Camera.b", v, k)
        if k and min(v[3 * k:]) < 0.0:
            raise SchemaError("Camera.std: negative")
        ids = _u16s(body, _MEAS.size + 32 * k, k)
        _check_id_list("Camera.id", ids, n, agent)
        f = np.frombuffer(body, "<f8", 4 * k, _MEAS.size).copy()
        return cls(agent, seq, t_sim, t_wall_pub, np.array(ids, dtype=np.int64), f[:3 * k].reshape(k, 3), f[3 * k:], q)


@dataclass(slots=True)
class Range:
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
            _pack_header(3, _MEAS.size + 18 * k), _MEAS.pack(self.agent, k, self.seq, self.t_sim, self.t_wall_pub),
            _f64(self.r_m, (k,)).tobytes(), _f64(self.std_m, (k,)).tobytes(), _u16(self.ids, k)))

    @classmethod
    def decode(cls, buf, n: int | None = None) -> "Range":
        body = _body(buf, cls)
        agent, k, seq, t_sim, t_wall_pub = _dec_meas_head("Range", body, n)
        _check_count("Range", body, _MEAS.size + 18 * k, k)
        v = _f64s(body, _MEAS.size, 2 * k)  # r (k), std (k)
        if not _all_finite(v):
            raise SchemaError("Range.r/std: not finite")
        if k and min(v[:k]) <= 0.0:
            raise SchemaError("Range.r: must be > 0")
        if k and min(v[k:]) < 0.0:
            raise SchemaError("Range.std: negative")
        ids = _u16s(body, _MEAS.size + 16 * k, k)
        _check_id_list("Range.id", ids, n, agent)
        f = np.frombuffer(body, "<f8", 2 * k, _MEAS.size).copy()
        return cls(agent, seq, t_sim, t_wall_pub, np.array(ids, dtype=np.int64), f[:k], f[k:])


# ------------------------------------------------------------------ Share

_SHARE = struct.Struct("<HHQdd4d")  # 60 bytes


@dataclass(slots=True)
class Share:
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
    def decode(cls, buf, n: int | None = None) -> "Share":
        body = _body(buf, cls)
        if len(body) < _SHARE.size:
            raise SchemaError(f"Share: body truncated ({len(body)} bytes < {_SHARE.size})", reason="length")
        agent, k, seq, t_sim, t_meas, *q = _SHARE.unpack_from(body, 0)
        _check_id("Share.agent", agent, n)
        if not (math.isfinite(t_sim) and math.isfinite(t_meas)):
            raise SchemaError("Share.t_sim/t_meas: not finite")
        _unit_q("Share.q_ned_body", q)
        _check_count("Share", body, _SHARE.size + 68 * k, k)
        v = _f64s(body, _SHARE.size, 8 * k)  # b (k*3), bstar (k*3), r (k), dstar (k)
        u = _u16s(body, _SHARE.size + 64 * k, 2 * k)
        ids, flags = u[:k], u[k:]
        if k:
            bb = v[:6 * k]
            if not _all_finite(bb):
                raise SchemaError("Share.b/bstar: not finite")
            _check_unit_flat("Share.b|bstar", bb, 2 * k)  # rows 0..k-1 b, k..2k-1 bstar
            for x in v[6 * k:]:  # r, dstar: NaN allowed (compares False), else finite > 0
                if x <= 0.0 or x == math.inf:
                    raise SchemaError("Share.r/dstar: must be > 0 and finite, or NaN")
            if not all(0 < fl <= 3 for fl in flags):
                raise SchemaError("Share.flags: must be a nonzero combination of EDGE_BEARING (1) and EDGE_DISTANCE (2)")
            for fl, dstar in zip(flags, v[7 * k:]):
                if fl & EDGE_DISTANCE and dstar != dstar:
                    raise SchemaError("Share.dstar: a distance edge needs d*")
        _check_id_list("Share.id", ids, n, agent)
        f = np.frombuffer(body, "<f8", 8 * k, _SHARE.size).copy()
        return cls(agent, seq, t_sim, t_meas, np.array(q, dtype=np.float64), np.array(ids, dtype=np.int64),
                   np.array(flags, dtype=np.int64), f[:3 * k].reshape(k, 3), f[6 * k:7 * k],
                   f[3 * k:6 * k].reshape(k, 3), f[7 * k:])


# ------------------------------------------------------------------ State

_STATE_I = struct.Struct("<HBBIQQQQQ")  # 48 bytes
_STATE_F = struct.Struct("<26d")  # 208 bytes
_STATE_SIZE = _STATE_I.size + _STATE_F.size  # 256
_NAN3 = (math.nan,) * 3
_NAN4 = (math.nan,) * 4


def _t3(a) -> tuple:
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(slots=True)
class State:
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
    def decode(cls, buf, n: int | None = None) -> "State":
        body = _body(buf, cls)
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


# ------------------------------------------------------------------ Event

_EVENT = struct.Struct("<hBBHHdd")  # 24 bytes
_LEVELS = frozenset(int(x) for x in Level)


@dataclass(slots=True)
class Event:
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
    def decode(cls, buf, n: int | None = None) -> "Event":
        body = _body(buf, cls)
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
class Metrics:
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
    def decode(cls, buf, n: int | None = None) -> "Metrics":
        body = _body(buf, cls)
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
class Formation:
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
    def decode(cls, buf, n: int | None = None) -> "Formation":
        body = _body(buf, cls)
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


# ------------------------------------------------------------------ Pose

_POSE = struct.Struct("<HHIQdd3d4d3d")  # 112 bytes
POSE_STALE, POSE_EXTRAPOLATED = 1, 2


@dataclass(slots=True)
class Pose:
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
    def decode(cls, buf, n: int | None = None) -> "Pose":
        body = _body(buf, cls)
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


# ------------------------------------------------------------------ dispatch

Message = Union[Clock, Camera, Range, Share, State, Event, Metrics, Formation, Pose]
_CLASSES: dict[MsgType, type] = {c.TYPE: c for c in (Clock, Camera, Range, Share, State, Event, Metrics, Formation, Pose)}


def decode(buf, n: int | None = None) -> Message:
    """Decode any bus payload (bytes, memoryview or zenoh.ZBytes); SchemaError if malformed."""
    buf = _as_buffer(buf)
    return _CLASSES[peek_type(buf)].decode(buf, n)
