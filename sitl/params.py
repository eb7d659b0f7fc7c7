"""The parameters of one simulated vehicle and its parameter protocol: its profile's parameters,
with the read-only ones bound to the vehicle, served by PARAM_REQUEST_LIST / PARAM_REQUEST_READ /
PARAM_SET (each value checked against its range) with PARAM_VALUE answers."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING

from swarm_bridge.autopilot_profiles import AutopilotProfile, profile

from .mav import mavlink

if TYPE_CHECKING:
    from .autopilot import Vehicle

__all__ = ["Param", "ParamProtocol"]

_INT32 = 6  # MAV_PARAM_TYPE_INT32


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


class ParamProtocol:
    """The parameter protocol of one vehicle over `vehicle.params`. INT32 values travel bytewise in
    the float on a `param_bytewise` profile (PX4), else as a C cast (ArduPilot). An accepted
    PARAM_SET is reported to the fleet (`Fleet.param_changed`); one out of range is refused with
    a STATUSTEXT; both are answered with the parameter's PARAM_VALUE."""

    def __init__(self, vehicle: "Vehicle"):
        self.vehicle = vehicle
        self.params = vehicle.params
        self.names = list(vehicle.params)
        self.bytewise = vehicle.profile.param_bytewise

    def on_request_list(self, m) -> None:
        for k in range(len(self.names)):
            self._send(k)

    def on_request_read(self, m) -> None:
        if m.param_index >= 0:
            if m.param_index < len(self.names):
                self._send(m.param_index)
            return
        name = _param_id(m.param_id)
        if name in self.params:
            self._send(self.names.index(name))

    def on_set(self, m) -> None:
        name = _param_id(m.param_id)
        par = self.params.get(name)
        if par is None:
            return
        v = self.vehicle
        if par.ptype == _INT32 and self.bytewise:
            val = float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
        else:
            val = float(m.param_value)
        if math.isfinite(val) and par.lo <= val <= par.hi:
            par.value = int(round(val)) if par.ptype == _INT32 else val
            v.fleet.param_changed(v, name)
        else:
            v.statustext(mavlink.MAV_SEVERITY_WARNING, f"param {name}: value out of range")
        self._send(self.names.index(name))

    def _send(self, k: int) -> None:
        name = self.names[k]
        par = self.params[name]
        if par.ptype == _INT32 and self.bytewise:
            value = struct.unpack("<f", struct.pack("<i", int(par.value)))[0]
        else:
            value = float(par.value)
        self.vehicle.send(mavlink.MAVLink_param_value_message(name.encode(), value, par.ptype, len(self.names), k))
