"""The bus schema's numbers: version, magic, edge kinds, State flags, message types, event levels and codes.

The byte layouts that use them are in swarm_bridge/bus/schema.py's docstring and docs/bus.md.
"""

from __future__ import annotations

import enum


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
