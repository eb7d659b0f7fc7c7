"""Zenoh key expressions of the bus, all under `sb/<run_id>/`.

    sb/<run>/clock                 Clock      SITL sim clock (100 Hz sim time)
    sb/<run>/agent/<i>/camera      Camera     bearings measured by agent i's camera
    sb/<run>/agent/<i>/range       Range      ranges measured by agent i
    sb/<run>/agent/<i>/share       Share      what agent i shares with its neighbours
    sb/<run>/agent/<i>/state       State      agent i's state (recording, monitor)
    sb/<run>/agent/<i>/event       Event      agent i's events
    sb/<run>/event/<source>        Event      events of non-agent processes (sitl, rehearsal, recorder)
    sb/<run>/metrics               Metrics    rehearsal monitor
    sb/<run>/formation             Formation  queryable (served by the SITL and/or the rehearsal)
    sb/<run>/alive/agent/<i>       liveliness token of agent i
    sb/<run>/alive/sitl            liveliness token of the SITL world
    sb/<run>/alive/recorder        liveliness token of the recorder

A run id is one key chunk: letters, digits, `_`, `-`, `.` (no `/`, `*`, `$`, `?`, `#`).
"""

from __future__ import annotations

import re

__all__ = [
    "ROOT", "check_run_id", "prefix", "clock", "camera", "range_", "share", "state", "event",
    "source_event", "metrics", "formation", "alive_agent", "alive_sitl", "alive_recorder", "pose", "alive_sensors",
    "all_agents", "alive_all", "agent_from_key", "KINDS",
]

ROOT = "sb"
KINDS = ("camera", "range", "share", "state", "event")
_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def check_run_id(run_id: str) -> str:
    """Return run_id if it is a valid single key chunk, else raise ValueError (one line)."""
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r}: use 1-64 letters, digits, '_', '-', '.'")
    return run_id


def prefix(run_id: str = "default") -> str:
    return f"{ROOT}/{check_run_id(run_id)}"


def clock(run_id: str = "default") -> str:
    return f"{prefix(run_id)}/clock"


def _agent(run_id: str, i: int | str, kind: str) -> str:
    return f"{prefix(run_id)}/agent/{i}/{kind}"


def camera(run_id: str, i: int | str) -> str:
    return _agent(run_id, i, "camera")


def range_(run_id: str, i: int | str) -> str:
    return _agent(run_id, i, "range")


def share(run_id: str, i: int | str) -> str:
    return _agent(run_id, i, "share")


def state(run_id: str, i: int | str) -> str:
    return _agent(run_id, i, "state")


def event(run_id: str, i: int | str) -> str:
    return _agent(run_id, i, "event")


def source_event(run_id: str, source: str) -> str:
    """Events of a non-agent process: source in {"sitl", "rehearsal", "recorder", "sensors"} (or `*`)."""
    return f"{prefix(run_id)}/event/{source}"


def pose(run_id: str, i: int | str) -> str:
    """Agent i's pose in the shared NED frame (ground-station sensors)."""
    return _agent(run_id, i, "pose")


def alive_sensors(run_id: str = "default") -> str:
    return f"{prefix(run_id)}/alive/sensors"


def metrics(run_id: str = "default") -> str:
    return f"{prefix(run_id)}/metrics"


def formation(run_id: str = "default") -> str:
    return f"{prefix(run_id)}/formation"


def alive_agent(run_id: str, i: int | str) -> str:
    return f"{prefix(run_id)}/alive/agent/{i}"


def alive_sitl(run_id: str = "default") -> str:
    return f"{prefix(run_id)}/alive/sitl"


def alive_recorder(run_id: str = "default") -> str:
    return f"{prefix(run_id)}/alive/recorder"


def all_agents(run_id: str, kind: str = "*") -> str:
    """Wildcard over every agent's `kind` (camera, range, share, state, event or `*`)."""
    return f"{prefix(run_id)}/agent/*/{kind}"


def alive_all(run_id: str = "default") -> str:
    return f"{prefix(run_id)}/alive/**"


def agent_from_key(key: str) -> int | None:
    """`sb/<run>/agent/<i>/<kind>` or `sb/<run>/alive/agent/<i>` -> i; None for other keys."""
    parts = str(key).split("/")
    for k in range(len(parts) - 1):
        if parts[k] == "agent" and parts[k + 1].isdigit():
            return int(parts[k + 1])
    return None
