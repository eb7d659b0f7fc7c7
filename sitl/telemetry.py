"""Telemetry of the SITL stub's fleet: the streams, their schedule in sim-time ticks, and the
builders that encode each stream for the due vehicles (vectorized per stream).

`Telemetry` is owned by `sitl.fleet.Fleet` (`fleet.telemetry`) and encodes what the vehicles
report; it reads the fleet's World, vehicles, homes and origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from controllers import geodesy, so3

from .flight_modes import AUTO_LAND, AUTO_TAKEOFF
from .mav import FAST, Codec, mavlink

if TYPE_CHECKING:
    from .fleet import Fleet

__all__ = ["Stream", "STREAMS", "Telemetry"]

_I32 = 2**31 - 1


@dataclass(frozen=True)
class Stream:
    msg_id: int
    name: str
    default_hz: float


# PX4-like default rates (Hz)
STREAMS = (
    Stream(0, "HEARTBEAT", 1.0),
    Stream(1, "SYS_STATUS", 1.0),
    Stream(2, "SYSTEM_TIME", 1.0),
    Stream(245, "EXTENDED_SYS_STATE", 1.0),
    Stream(242, "HOME_POSITION", 0.5),
    Stream(30, "ATTITUDE", 20.0),
    Stream(31, "ATTITUDE_QUATERNION", 10.0),
    Stream(32, "LOCAL_POSITION_NED", 10.0),
    Stream(33, "GLOBAL_POSITION_INT", 5.0),
)

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)



class Telemetry:
    """Stream scheduling (SET_MESSAGE_INTERVAL semantics) and the per-stream telemetry builders of
    every vehicle of `fleet` (whose vehicles exist when this is built).

    `interval[s, i]`: stream s of vehicle i every that many ticks (0 = off); `next_due[s, i]`: the
    tick it is due next."""

    def __init__(self, fleet: "Fleet"):
        self.fleet = fleet
        self.world = fleet.world
        self.vehicles = fleet.vehicles
        self.profile = fleet.profile
        self.dt_ns = fleet.dt_ns
        self._geo_tick = -1
        self._geo = None
        n = self.world.n
        self.streams = STREAMS
        self.stream_index = {s.msg_id: k for k, s in enumerate(STREAMS)}
        self.interval = np.zeros((len(STREAMS), n), dtype=np.int64)
        for k, s in enumerate(STREAMS):
            self.interval[k] = self._ticks(1e6 / s.default_hz)
        self.next_due = np.zeros((len(STREAMS), n), dtype=np.int64)
        self._builders = [getattr(self, "_tm_" + s.name.lower()) for s in STREAMS]

    def _ticks(self, interval_us: float) -> int:
        return max(1, int(round(interval_us * 1e-6 / self.world.dt)))

    def set_interval(self, s: int, i: int, interval_us: float) -> None:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, else microseconds."""
        if interval_us < 0:
            self.interval[s, i] = 0
        elif interval_us == 0:
            self.interval[s, i] = self._ticks(1e6 / self.streams[s].default_hz)
        else:
            self.interval[s, i] = self._ticks(interval_us)
        iv = max(1, int(self.interval[s, i]))
        # the stream's grid (telemetry()), from the next tick on (this tick's telemetry has run)
        self.next_due[s, i] = -(-(self.world.tick + 1) // iv) * iv


    def send_due(self) -> None:
        """Encode every stream due at the current tick into the outboxes of the vehicles that
        have a client.

        Each stream runs on the grid of multiples of its interval in ticks, with or without a
        client (as an autopilot's streams run whether anyone listens): every vehicle at the same
        rate reports at the same ticks, however its agent's requests and connection were timed,
        so a stream is built once per period for all of them instead of on most ticks for a few
        (a builder's cost is per call, not per vehicle)."""
        tick = self.world.tick
        due_all = (self.next_due <= tick) & (self.interval > 0)
        if not due_all.any():
            return
        for s in np.nonzero(due_all.any(axis=1))[0]:
            due = np.nonzero(due_all[s])[0]
            iv = self.interval[s, due]
            on = iv > 0  # a stream another thread turned off since due_all was read (tests do)
            due, iv = due[on], iv[on]
            self.next_due[s, due] = (tick // iv + 1) * iv
            idx = due[self.fleet.has_client[due]]
            if len(idx):
                self._builders[s](idx)

    # -- telemetry builders (vectorized per stream over the due vehicles) ---------------------------
    def _time_boot_ms(self) -> int:
        return (self.world.tick * self.dt_ns // 1_000_000) & 0xFFFFFFFF

    def _tm_heartbeat(self, idx) -> None:
        w = self.world
        ap, mav_type = self.profile.mav_autopilot, self.profile.mav_type
        for i in idx:
            v = self.vehicles[i]
            armed = bool(w.armed[i])
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED \
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            modes = v.modes
            if modes.mode.startswith("AUTO"):
                base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            if armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
            v.send(mavlink.MAVLink_heartbeat_message(mav_type, ap, base, modes.custom_mode, status, 3))

    def _tm_sys_status(self, idx) -> None:
        for i in idx:
            self.vehicles[i].send(mavlink.MAVLink_sys_status_message(
                _SENSORS, _SENSORS, _SENSORS, 100, 16200, -1, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0))

    def _tm_system_time(self, idx) -> None:
        tb = self._time_boot_ms()
        unix_us = self.fleet.unix_start_us + self.world.tick * self.dt_ns // 1000
        for i in idx:
            self.vehicles[i].send(mavlink.MAVLink_system_time_message(unix_us, tb))

    def _tm_extended_sys_state(self, idx) -> None:
        z = self.world.p_ned[:, 2]
        auto_kind = self.fleet.auto_kind
        for i in idx:
            if auto_kind[i] == AUTO_TAKEOFF:
                ls = mavlink.MAV_LANDED_STATE_TAKEOFF
            elif auto_kind[i] == AUTO_LAND:
                ls = mavlink.MAV_LANDED_STATE_LANDING
            else:
                ls = mavlink.MAV_LANDED_STATE_IN_AIR if z[i] < -0.05 else mavlink.MAV_LANDED_STATE_ON_GROUND
            self.vehicles[i].send(mavlink.MAVLink_extended_sys_state_message(0, ls))

    def geo(self):
        """Per vehicle, at the current tick (cached): (lat_deg, lon_deg, alt_m) (n,) of the true
        position and R_here_world (n, 3, 3), world NED -> the vehicle's own local NED (the frame a
        real autopilot reports attitude and velocity in; identity at the origin)."""
        w = self.world
        if self._geo_tick != w.tick:
            lat, lon, alt = geodesy.ned_to_geodetic(w.p_ned, self.fleet.origin)
            R = np.swapaxes(geodesy.ned_rotation(lat, lon, self.fleet.origin), -1, -2)
            self._geo, self._geo_tick = (lat, lon, alt, R), w.tick
        return self._geo

    def R_local_body(self, idx) -> np.ndarray:
        """(len(idx), 3, 3) attitude body FRD -> the vehicle's own local NED."""
        return self.geo()[3][idx] @ self.world.R_ned_body[idx]

    def _tm_home_position(self, idx) -> None:
        fl = self.fleet
        tu = self.world.tick * self.dt_ns // 1000
        for i in idx:
            x, y, z = (0.0, 0.0, 0.0) if fl.local_frame == "home" else fl.home_ned[i].tolist()
            self.vehicles[i].send(mavlink.MAVLink_home_position_message(
                int(round(fl.home_lat[i] * 1e7)), int(round(fl.home_lon[i] * 1e7)),
                int(round(fl.home_alt_m[i] * 1000)), x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, tu))

    def _send_rows(self, msg_id: int, idx, rows: np.ndarray, *tail) -> None:
        """One frame of `msg_id` per vehicle idx[k], of the wire values (time_boot_ms, *rows[k],
        *tail); rows (len(idx), F). All of them packed in one Codec.encode_fast_many call."""
        fm = FAST[msg_id]
        names = fm.dtype.names
        F = rows.shape[1]
        if 1 + F + len(tail) != len(names):
            raise ValueError(f"message {msg_id}: {1 + F + len(tail)} values for {len(names)} fields")
        rec = np.empty(len(idx), fm.dtype)
        rec[names[0]] = self._time_boot_ms()
        for j in range(F):
            rec[names[1 + j]] = rows[:, j]
        for name, x in zip(names[1 + F:], tail):
            rec[name] = x
        vs = self.vehicles
        idx = idx.tolist()
        for i, frame in zip(idx, Codec.encode_fast_many(fm, rec, [vs[i].codec for i in idx])):
            vs[i].outbox.append(frame)

    def _tm_attitude(self, idx) -> None:
        w = self.world
        roll, pitch, yaw = so3.matrix_to_euler_zyx(self.R_local_body(idx))
        rows = np.column_stack([roll, pitch, yaw, w.w_body[idx]])
        self._send_rows(30, idx, rows)

    def _tm_attitude_quaternion(self, idx) -> None:
        w = self.world
        q = so3.matrix_to_quat_wxyz(self.R_local_body(idx))
        rows = np.column_stack([q, w.w_body[idx]])  # q1..q4 = w, x, y, z; body rates
        self._send_rows(31, idx, rows, 0.0, 0.0, 0.0, 0.0)  # no covariance

    def _tm_local_position_ned(self, idx) -> None:
        w, fl = self.world, self.fleet
        if fl.local_frame == "home":
            lat, lon, alt, _ = self.geo()
            p = np.stack([geodesy.geodetic_to_ned(lat[i], lon[i], alt[i], fl.home_geo[i]) for i in idx])
            o = fl.origin
            v = np.stack([geodesy.ned_rotation(o.lat_deg, o.lon_deg, fl.home_geo[i]) @ w.v_ned[i] for i in idx])
            rows = np.column_stack([p, v])
        else:
            rows = np.column_stack([w.p_ned[idx], w.v_ned[idx]])
        self._send_rows(32, idx, rows)

    def _tm_global_position_int(self, idx) -> None:
        w = self.world
        lat, lon, alt, R = self.geo()
        v_local = np.einsum("nij,nj->ni", R[idx], w.v_ned[idx])
        # int32 fields: lat/lon in 1e-7 deg, altitudes in mm (a vehicle 2147 km up would not fit)
        cols = [np.clip(np.round(lat[idx] * 1e7), -900_000_000, 900_000_000),
                np.round((np.mod(lon[idx] + 180.0, 360.0) - 180.0) * 1e7),
                np.clip(np.round(alt[idx] * 1000), -_I32, _I32),
                np.clip(np.round((alt[idx] - self.fleet.home_alt_m[idx]) * 1000), -_I32, _I32)]
        vcm = np.clip(np.round(v_local * 100), -32767, 32767)
        _, _, yaw = so3.matrix_to_euler_zyx(self.R_local_body(idx))
        hdg = np.round(np.degrees(yaw) * 100) % 36000
        rows = np.column_stack(cols + [vcm, hdg]).astype(np.int64)
        self._send_rows(33, idx, rows)

    def one_shot(self, msg_id: int):
        """A builder for REQUEST_MESSAGE of `msg_id` (callable(vehicle)), or None if unsupported."""
        if msg_id == 148:
            return self._autopilot_version
        s = self.stream_index.get(msg_id)
        if s is None:
            return None
        b = self._builders[s]
        return lambda v: b(np.array([v.i]))

    def _autopilot_version(self, v) -> None:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        if self.profile.param_bytewise:
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        else:
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        sw = self.profile.sw_version
        v.send(mavlink.MAVLink_autopilot_version_message(
            caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5B000000 + v.sysid, [0] * 18))
