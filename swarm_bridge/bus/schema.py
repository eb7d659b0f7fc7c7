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
`ShareColumns.decode(buf, n)` checks a Share exactly as `Share.decode` does and keeps its fields
as Python values (no arrays: an agent reads one entry of each Share it receives).
"""

from __future__ import annotations

from typing import Union

__all__ = [
    "SCHEMA_VERSION", "MAGIC", "SchemaError", "MsgType", "EventCode", "Level",
    "Clock", "Camera", "Range", "Share", "ShareColumns", "ShareEncoder", "State", "Event", "Metrics", "Formation", "Pose",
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

from .codes import (
    SCHEMA_VERSION, MAGIC, UNIT_TOL, EDGE_BEARING, EDGE_DISTANCE, STATE_HOLD, STATE_STALE,
    STATE_HEARTBEAT_LOST, STATE_MIN_SEPARATION, STATE_GEOFENCE, STATE_SATURATED, STATE_OFFBOARD,
    STATE_ARMED, STATE_STOPPING, STATE_AIRBORNE, STATE_PREFLIGHT, STATE_TAKEOFF, STATE_WAIT_SWARM,
    STATE_FORMATION, STATE_LANDING, STATE_LANDED, STATE_FLIGHT_FAILED, STATE_PHASES, STATE_FLAG_NAMES,
    MODE_UNKNOWN, MODE_RIGID_BODY, MODE_MULTIROTOR, SOURCE_SITL, SOURCE_REHEARSAL, SOURCE_RECORDER,
    SOURCE_SENSORS, SchemaError, MsgType, Level, EventCode)
from .wire import HEADER_SIZE, _as_buffer, peek_type
from .measurements import Clock, Camera, Range
from .vehicle_messages import Share, ShareColumns, ShareEncoder, State, POSE_STALE, POSE_EXTRAPOLATED, Pose
from .run_messages import Event, Metrics, Formation

# ------------------------------------------------------------------ dispatch

Message = Union[Clock, Camera, Range, Share, State, Event, Metrics, Formation, Pose]
_CLASSES: dict[MsgType, type] = {c.TYPE: c for c in (Clock, Camera, Range, Share, State, Event, Metrics, Formation, Pose)}


def decode(buf, n: int | None = None) -> Message:
    """Decode any bus payload (bytes, memoryview or zenoh.ZBytes); SchemaError if malformed."""
    buf = _as_buffer(buf)
    return _CLASSES[peek_type(buf)]._decode_body(memoryview(buf)[HEADER_SIZE:], n)
