"""The parameters of one simulated vehicle: its profile's, with the read-only ones bound to the
vehicle (PARAM_SET checks each against its range)."""

from __future__ import annotations

from dataclasses import dataclass

from swarm_bridge.autopilot_profiles import AutopilotProfile, profile

__all__ = ["Param"]


@dataclass
class Param:
    value: float
    ptype: int  # MAV_PARAM_TYPE: 6 INT32, 9 REAL32
    lo: float
    hi: float


def _params(autopilot: str | AutopilotProfile, sysid: int, max_speed: float) -> dict[str, Param]:
    """The parameters of one vehicle of flavour `autopilot` (its profile's, with the read-only
    ones bound to the vehicle's system id and --max-speed)."""
    out = {}
    for ps in profile(autopilot).params:
        value, lo, hi = ps.value_range(sysid, max_speed)
        out[ps.name] = Param(value, ps.ptype, lo, hi)
    return out


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\x00", 1)[0]
