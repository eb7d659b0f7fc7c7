"""What comes back from one vehicle: every pending frame drained, the newest state kept in
`Telemetry`, and the vehicle identified from its HEARTBEAT (system and component id, autopilot
flavour and so its profile).

Timing is kept twice: our monotonic receive time (`t_*`, for timeouts) and the vehicle's
`time_boot_ms` of each sample (`*_boot_ms`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from swarm_bridge.autopilot_profiles import PROFILES, PX4, AutopilotProfile, profile_for_heartbeat
from swarm_bridge.mavlink_fast import FAST_RX, split_frames

from .port import LinkError, MavPort

__all__ = ["Telemetry", "Receiver", "MAV_MODE_FLAG_SAFETY_ARMED"]

MAV_MODE_FLAG_SAFETY_ARMED = 128

# Messages the link uses; other frames in a datagram are skipped before CRC and decode.
_WANTED = frozenset({0, 22, 31, 32, 77})  # HEARTBEAT, PARAM_VALUE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, COMMAND_ACK
# and for a whole flight (swarm_bridge.flight): SYS_STATUS, GLOBAL_POSITION_INT, EKF_STATUS_REPORT (ArduPilot's
# dialect: decoded here from its payload), ESTIMATOR_STATUS, HOME_POSITION, EXTENDED_SYS_STATE, STATUSTEXT
_WANTED_FLIGHT = _WANTED | {1, 33, 193, 230, 242, 245, 253}


@dataclass
class Telemetry:
    """Latest vehicle state, updated by `Receiver.poll()`. Times: monotonic seconds (ours)."""

    q_ned_body: tuple[float, float, float, float] | None = None  # w, x, y, z; body FRD -> NED
    w_body: tuple[float, float, float] | None = None  # rollspeed, pitchspeed, yawspeed rad/s, FRD
    t_attitude: float = -math.inf  # our monotonic receive time
    attitude_boot_ms: int = -1  # vehicle's time_boot_ms of that sample
    p_ned: tuple[float, float, float] | None = None  # LOCAL_POSITION_NED x, y, z metres
    v_ned: tuple[float, float, float] | None = None
    t_position: float = -math.inf
    position_boot_ms: int = -1
    t_heartbeat: float = -math.inf
    heartbeats: int = 0
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    autopilot_type: int | None = None  # MAV_AUTOPILOT_* from the vehicle's HEARTBEAT
    acks: dict[int, tuple[int, float]] = field(default_factory=dict)  # command -> (result, t)
    params: dict[str, tuple[float, float]] = field(default_factory=dict)  # PARAM_VALUE name -> (value, t)
    received: int = 0
    bad_data: int = 0
    # a whole flight (VehicleLink(flight=True)); monotonic receive times
    global_position: tuple[float, float, float] | None = None  # GLOBAL_POSITION_INT lat, lon deg, alt m AMSL
    relative_alt_m: float = math.nan
    t_global: float = -math.inf
    home: tuple[float, ...] | None = None  # HOME_POSITION lat, lon deg, alt m AMSL, x, y, z m (local NED)
    t_home: float = -math.inf
    landed_state: int = 0  # EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE_*), 0 unknown
    t_landed_state: float = -math.inf
    estimator_flags: int | None = None  # ESTIMATOR_STATUS.flags (PX4)
    ekf_flags: int | None = None  # EKF_STATUS_REPORT.flags (ArduPilot)
    t_estimator: float = -math.inf
    sensors_health: int | None = None  # SYS_STATUS.onboard_control_sensors_health
    sensors_present: int = 0
    statustexts: list = field(default_factory=list)  # (monotonic t, severity, text), newest last (bounded)

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


class Receiver:
    """Reads one `MavPort`, from one thread: `poll()` drains everything pending into `tel`.

    The vehicle is the first system whose HEARTBEAT is a vehicle's (not a GCS's, not another
    companion's): from then on `target_system`/`target_component` address our commands and other
    systems on a shared link are ignored; `autopilot` is its profile's name ("generic" when no
    profile of `profiles` knows its HEARTBEAT.autopilot) and `profile` how it is commanded (PX4's,
    MAVLink's standard DO_SET_MODE and custom_mode packing, for an unknown autopilot).
    flight: also keep what a whole flight checks (position fix, home, landed state, estimator).
    """

    def __init__(self, port: MavPort, flight: bool = False, profiles: tuple[AutopilotProfile, ...] = PROFILES) -> None:
        self.port = port
        self.conn = port.conn
        self.mav = port.mav
        self._udp = port.udp
        self.signing = port.signing
        self.flight = flight
        self._wanted = _WANTED_FLIGHT if flight else _WANTED
        self.tel = Telemetry()
        self.target_system = 0
        self.target_component = 0
        self.profiles = tuple(profiles)
        self.autopilot: str | None = None  # a profile's name, or "generic"
        self.profile: AutopilotProfile = PX4

    def poll(self, wait_s: float = 0.0) -> int:
        """Drain pending messages (after waiting up to wait_s for the first). -> count handled.

        UDP links are read datagram by datagram and each one parsed whole with the dialect's
        `parse_buffer` (a SITL or PX4 packs several frames per datagram); this skips mavutil's
        per-message bookkeeping, which costs more than the decode. Other links use recv_msg.
        """
        n = 0
        if wait_s > 0:
            self.conn.select(wait_s)
        if self._udp is not None:
            sock, server = self._udp, self.conn.udp_server
            mav = self.mav
            while True:
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ECONNREFUSED from an earlier send to a closed port, etc.
                    break
                if server:  # udpin: replies go to every client heard (as mavudp.recv does)
                    self.conn.clients.add(addr)
                    self.conn.clients_last_alive[addr] = time.time()
                # #31 and #32 without pymavlink's objects (mavlink_fast), unless signed; other
                # frames are skipped before CRC and decode unless the link uses them
                fast, data, bad = split_frames(data, self._wanted, {} if self.signing else FAST_RX)
                self.tel.bad_data += bad
                for msg_id, sysid, _compid, fields in fast:
                    n += 1
                    self.handle_fast(msg_id, sysid, fields)
                if not data:
                    continue
                try:
                    msgs = mav.parse_buffer(data) or ()
                except Exception:  # robust_parsing returns BAD_DATA; anything else is counted too
                    self.tel.bad_data += 1
                    mav.buf = bytearray()
                    mav.buf_index = 0
                    continue
                for msg in msgs:
                    n += 1
                    self.handle(msg)
            return n
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, ConnectionError):
                break
            if msg is None:
                break
            n += 1
            self.handle(msg)
        return n

    def handle_fast(self, msg_id: int, src_sys: int, f: tuple) -> None:
        """`handle` for the fields of a #31 / #32 frame (mavlink_fast.FAST_RX's field order)."""
        tel = self.tel
        tel.received += 1
        if self.target_system and src_sys != self.target_system:
            return  # another system on a shared link
        t = time.monotonic()
        if msg_id == 31:  # time_boot_ms, q1..q4, rollspeed, pitchspeed, yawspeed, repr_offset_q
            tel.q_ned_body = (f[1], f[2], f[3], f[4])
            tel.w_body = (f[5], f[6], f[7])
            tel.t_attitude = t
            tel.attitude_boot_ms = f[0]
        else:  # 32: time_boot_ms, x, y, z, vx, vy, vz
            tel.p_ned = (f[1], f[2], f[3])
            tel.v_ned = (f[4], f[5], f[6])
            tel.t_position = t
            tel.position_boot_ms = f[0]

    def handle(self, msg) -> None:
        """One decoded message (pymavlink's object) into `tel`."""
        t = time.monotonic()
        tel = self.tel
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            tel.bad_data += 1
            return
        tel.received += 1
        src_sys = msg.get_srcSystem()
        if mtype.startswith("UNKNOWN_"):  # pymavlink sets no header on a message outside the dialect
            buf = bytes(getattr(msg, "data", b"") or b"")
            src_sys = buf[5] if buf[:1] == b"\xfd" and len(buf) > 5 else buf[3] if len(buf) > 3 else 0
        if self.target_system and src_sys != self.target_system:
            return  # another system on a shared link
        if mtype == "ATTITUDE_QUATERNION":
            tel.q_ned_body = (msg.q1, msg.q2, msg.q3, msg.q4)
            tel.w_body = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            tel.t_attitude = t
            tel.attitude_boot_ms = msg.time_boot_ms
        elif mtype == "LOCAL_POSITION_NED":
            tel.p_ned = (msg.x, msg.y, msg.z)
            tel.v_ned = (msg.vx, msg.vy, msg.vz)
            tel.t_position = t
            tel.position_boot_ms = msg.time_boot_ms
        elif mtype == "HEARTBEAT":
            self._heartbeat(msg, src_sys, t)
        elif mtype == "COMMAND_ACK":
            tel.acks[msg.command] = (msg.result, t)
        elif mtype == "PARAM_VALUE":
            pid = msg.param_id
            if isinstance(pid, (bytes, bytearray)):
                pid = pid.split(b"\0", 1)[0].decode("ascii", "replace")
            tel.params[str(pid).rstrip("\0")] = (float(msg.param_value), t)
        elif self.flight:
            self._handle_flight(msg, mtype, t)

    def _heartbeat(self, msg, src_sys: int, t: float) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type == mavlink.MAV_TYPE_GCS:
            return  # not a vehicle (a GCS or another companion)
        if not self.target_system:
            self.target_system = src_sys
            self.target_component = msg.get_srcComponent()
            self.mav.srcSystem = src_sys  # a companion computer shares its vehicle's system id
        if msg.get_srcComponent() != self.target_component:
            return
        tel = self.tel
        tel.t_heartbeat = t
        tel.heartbeats += 1
        tel.base_mode = msg.base_mode
        tel.custom_mode = msg.custom_mode
        tel.system_status = msg.system_status
        tel.autopilot_type = msg.autopilot
        prof = profile_for_heartbeat(msg.autopilot, self.profiles)
        self.autopilot = "generic" if prof is None else prof.name
        self.profile = PX4 if prof is None else prof

    def _handle_flight(self, msg, mtype: str, t: float) -> None:
        tel = self.tel
        if mtype == "GLOBAL_POSITION_INT":
            tel.global_position = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            tel.relative_alt_m = msg.relative_alt * 1e-3
            tel.t_global = t
        elif mtype == "HOME_POSITION":
            tel.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3, msg.x, msg.y, msg.z)
            tel.t_home = t
        elif mtype == "EXTENDED_SYS_STATE":
            tel.landed_state = int(msg.landed_state)
            tel.t_landed_state = t
        elif mtype == "ESTIMATOR_STATUS":
            tel.estimator_flags = int(msg.flags)
            tel.t_estimator = t
        elif mtype == "SYS_STATUS":
            tel.sensors_health = int(msg.onboard_control_sensors_health)
            tel.sensors_present = int(msg.onboard_control_sensors_present)
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            tel.statustexts.append((t, int(msg.severity), text.rstrip("\0")))
            del tel.statustexts[:-20]
        elif mtype == "UNKNOWN_193":  # EKF_STATUS_REPORT: 5 float32 variances, then u16 flags
            buf = bytes(getattr(msg, "data", b"") or b"")  # the whole frame: header, payload, CRC
            hlen = 10 if buf[:1] == b"\xfd" else 6
            data = buf[hlen:hlen + buf[1]].ljust(22, b"\0") if len(buf) > 1 else bytes(22)  # MAVLink 2 trims zeros
            tel.ekf_flags = int.from_bytes(data[20:22], "little")
            tel.t_estimator = t

    def wait_heartbeat(self, timeout_s: float = 10.0, stop=None) -> str:
        """Send our HEARTBEAT (so a udpin peer learns our address) until the vehicle's arrives.

        -> autopilot name (a profile's, or "generic"). `stop()` -> True aborts (LinkError).
        """
        port = self.port
        t0 = time.monotonic()
        while self.tel.heartbeats == 0:
            if time.monotonic() - t0 > timeout_s:
                raise LinkError(f"{port.url}: no vehicle HEARTBEAT within {timeout_s:g} s")
            if stop is not None and stop():
                raise LinkError("stopped while waiting for the vehicle's HEARTBEAT")
            if time.monotonic() - port.t_heartbeat_sent >= 0.25:  # faster than 1 Hz until found
                port.send_heartbeat()
            self.poll(wait_s=0.05)
        return self.autopilot or "generic"
