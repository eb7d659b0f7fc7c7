"""The one adapter around pymavlink: MAVLink 2, the `common` dialect, a vehicle link.

pymavlink's `mavutil` picks its wire protocol from the environment (MAVLINK20) and keeps the
dialect in a module global, and sets MAVLINK_DIALECT when imported; importing this module does
none of that. `use_mavlink2()` does it, once, for whoever opens a connection (`VehicleLink` and the
ground-sensor endpoint call it in their constructors). Everything else in swarm_bridge goes
through this module: `from swarm_bridge.mavlink_link import mavlink` for message classes and
constants (the generated `common` dialect, imported directly), `VehicleLink` for a connection.

VehicleLink(url): any pymavlink connection string (`udpout:127.0.0.1:14540` to a SITL vehicle,
`udpin:0.0.0.0:14540`, `/dev/ttyACM0` or `serial:/dev/ttyUSB0:921600`). Our identity is an
onboard controller: HEARTBEAT type MAV_TYPE_ONBOARD_CONTROLLER (18), autopilot INVALID (8),
component MAV_COMP_ID_ONBOARD_COMPUTER (191), system id = the vehicle's once its HEARTBEAT is
seen. Timing is kept twice: the process's own monotonic clock (`time.monotonic()`, used for
timeouts; never `time.time()`) and the vehicle's `time_boot_ms` from its telemetry.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink  # message classes, MAV_* constants

from swarm_bridge.autopilot_profiles import PROFILES, PX4, AutopilotProfile, profile_for_heartbeat
from swarm_bridge.errors import UserError
from swarm_bridge.mavlink_fast import FAST_RX, frame_of, split_frames
from swarm_bridge.mavlink_signing import use_verified_signing

__all__ = [
    "mavlink",
    "use_mavlink2",
    "VehicleLink",
    "Telemetry",
    "LinkError",
]

COMP_ID_ONBOARD_COMPUTER = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
MAV_MODE_FLAG_SAFETY_ARMED = 128


# Messages the link uses; other frames in a datagram are skipped before CRC and decode.
_WANTED = frozenset({0, 22, 31, 32, 77})  # HEARTBEAT, PARAM_VALUE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, COMMAND_ACK
# and for a whole flight (swarm_bridge.flight): SYS_STATUS, GLOBAL_POSITION_INT, EKF_STATUS_REPORT (ArduPilot's
# dialect: decoded here from its payload), ESTIMATOR_STATUS, HOME_POSITION, EXTENDED_SYS_STATE, STATUSTEXT
_WANTED_FLIGHT = _WANTED | {1, 33, 193, 230, 242, 245, 253}


def use_mavlink2():
    """pymavlink's `mavutil` set to MAVLink 2 framing (MAVLINK20=1, read by its connections) and
    the `common` dialect. Process-wide settings: called by the code that opens a connection,
    never at import. -> the mavutil module."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil  # its import sets MAVLINK_DIALECT (default 'all') and that dialect

    if mavutil.mavlink is not mavlink:
        mavutil.set_dialect("common")
    return mavutil


def __getattr__(name: str):
    if name == "mavutil":  # `from swarm_bridge.mavlink_link import mavutil`: set up on first use
        return use_mavlink2()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class LinkError(Exception):
    """A MAVLink operation failed (no heartbeat, command refused, mode not confirmed)."""


@dataclass
class Telemetry:
    """Latest vehicle state, updated by `VehicleLink.poll()`. Times: monotonic seconds (ours)."""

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


class VehicleLink:
    """One MAVLink connection to one vehicle, used from one thread.

    Context manager: `with VehicleLink(url) as link: link.wait_heartbeat(); ...`. `poll()` is
    non-blocking and drains everything pending, keeping the latest attitude, position and
    heartbeat; `fileno()` exposes the socket for `select` (None on links without one).
    """

    def __init__(self, url: str, source_system: int = 1, signing_key: bytes | None = None,
                 heartbeat_period_s: float = 1.0, flight: bool = False,
                 profiles: tuple[AutopilotProfile, ...] = PROFILES) -> None:
        """`signing_key`: this link's own 32-byte key (for a vehicle of a fleet:
        `mavlink_signing.derive_key(fleet_secret, sysid)`); None: unsigned. `profiles`: the
        autopilot flavours a vehicle's HEARTBEAT.autopilot is matched against."""
        self.url = url
        self._wanted = _WANTED_FLIGHT if flight else _WANTED
        self._mavutil = mavutil = use_mavlink2()
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                                   source_component=COMP_ID_ONBOARD_COMPUTER,
                                                   dialect="common", autoreconnect=False)
        except Exception as e:  # pymavlink raises bare OSError/SerialException/ValueError on bad URLs
            raise UserError(f"--mavlink {url}: cannot open: {e}") from None
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        self._udp = self.conn.port if isinstance(self.conn, mavutil.mavudp) else None
        self.signing = signing_key is not None
        if signing_key is not None:
            # link_id 0, timestamps from our wall clock (pymavlink's default); unsigned input refused
            self.mav.signing.sign_outgoing = True
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
            use_verified_signing(self.mav)  # verify before advancing the stream timestamp
        self.tel = Telemetry()
        self.target_system = 0
        self.target_component = 0
        self.heartbeat_period_s = heartbeat_period_s
        self._t_hb_sent = -math.inf
        self.t_open = time.monotonic()
        self.sent = 0
        self.profiles = tuple(profiles)
        self.autopilot: str | None = None  # a profile's name, or "generic"
        # how the vehicle is commanded: its flavour's profile; an autopilot no profile knows is
        # commanded as PX4 (MAVLink's standard DO_SET_MODE and custom_mode packing)
        self.profile: AutopilotProfile = PX4

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "VehicleLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass

    def fileno(self) -> int | None:
        if isinstance(self.conn, self._mavutil.mavtcp) and self.conn.port is None:
            return None  # the peer closed the TCP connection (pymavlink dropped the socket)
        fd = getattr(self.conn, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def time_boot_ms(self) -> int:
        """Our own boot time for outgoing time_boot_ms fields (u32 wrap)."""
        return int((time.monotonic() - self.t_open) * 1000.0) & 0xFFFFFFFF

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> None:
        self.mav.send(msg)
        self.sent += 1

    def send_batch(self, msgs) -> None:
        """Send several messages in one write: over UDP one datagram holding their frames
        back to back (PX4, ArduPilot and MAVProxy parse every frame of a datagram), which costs
        one syscall and one wake-up of the receiver instead of one per message. Unsigned #84
        and #82 are framed by `mavlink_fast` (the same bytes as pymavlink's)."""
        mav = self.mav
        frames = []
        for m in msgs:
            f = None if self.signing else frame_of(m, mav.seq, mav.srcSystem, mav.srcComponent)
            frames.append(f if f is not None else m.pack(mav))  # pymavlink signs when signing is on
            mav.seq = (mav.seq + 1) % 256
        buf = b"".join(frames)
        mav.total_packets_sent += len(frames)
        mav.total_bytes_sent += len(buf)
        mav.file.write(buf)
        self.sent += len(frames)

    def send_heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                mavlink.MAV_STATE_ACTIVE)
        self._t_hb_sent = time.monotonic()

    def heartbeat_due(self, now: float | None = None) -> None:
        """Send our 1 Hz HEARTBEAT if its period has elapsed."""
        now = time.monotonic() if now is None else now
        if now - self._t_hb_sent >= self.heartbeat_period_s:
            self.send_heartbeat()

    def command_long(self, command: int, params: tuple[float, ...] = (), timeout_s: float = 1.5,
                     retries: int = 3, between=None) -> int:
        """COMMAND_LONG with COMMAND_ACK wait (confirmation counter increments on retry).

        `between()` runs after each poll while waiting (e.g. to keep streaming hold setpoints;
        an exception it raises ends the wait). Returns MAV_RESULT; raises LinkError when no ACK
        arrives after all retries.
        """
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(retries):
            t_sent = time.monotonic()
            self.mav.command_long_send(self.target_system, self.target_component, command, attempt, *p)
            while time.monotonic() - t_sent < timeout_s:
                self.poll(wait_s=0.02)
                if between is not None:
                    between()
                ack = self.tel.acks.get(command)
                if ack is not None and ack[1] >= t_sent:
                    return ack[0]
                self.heartbeat_due()
        raise LinkError(f"command {command}: no COMMAND_ACK after {retries} tries")

    def set_param(self, name: str, value: float, param_type: int, timeout_s: float = 1.0, retries: int = 3) -> float:
        """PARAM_SET and wait for the vehicle's PARAM_VALUE echo. -> the value it reports.

        The value goes as a float (ArduPilot casts it; PX4 INT32 params would need the bytewise
        encoding, not used here). Raises LinkError without an echo after all retries.
        """
        for _ in range(retries):
            t_sent = time.monotonic()
            self.mav.param_set_send(self.target_system, self.target_component, name.encode(), float(value), param_type)
            while time.monotonic() - t_sent < timeout_s:
                self.poll(wait_s=0.02)
                got = self.tel.params.get(name)
                if got is not None and got[1] >= t_sent:
                    return got[0]
                self.heartbeat_due()
        raise LinkError(f"PARAM_SET {name}: no PARAM_VALUE after {retries} tries")

    def request_message_interval(self, msg_id: int, rate_hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 message id, param2 interval in us."""
        return self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate_hz))

    # ------------------------------------------------------------------ receiving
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
                    self._handle_fast(msg_id, sysid, fields)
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
                    self._handle(msg)
            return n
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, ConnectionError):
                break
            if msg is None:
                break
            n += 1
            self._handle(msg)
        return n

    def _handle_fast(self, msg_id: int, src_sys: int, f: tuple) -> None:
        """`_handle` for the fields of a #31 / #32 frame (mavlink_fast.FAST_RX's field order)."""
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

    def _handle(self, msg) -> None:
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
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type == mavlink.MAV_TYPE_GCS:
                return  # not a vehicle (a GCS or another companion)
            if not self.target_system:
                self.target_system = src_sys
                self.target_component = msg.get_srcComponent()
                self.mav.srcSystem = src_sys  # a companion computer shares its vehicle's system id
            if msg.get_srcComponent() != self.target_component:
                return
            tel.t_heartbeat = t
            tel.heartbeats += 1
            tel.base_mode = msg.base_mode
            tel.custom_mode = msg.custom_mode
            tel.system_status = msg.system_status
            tel.autopilot_type = msg.autopilot
            prof = profile_for_heartbeat(msg.autopilot, self.profiles)
            self.autopilot = "generic" if prof is None else prof.name
            self.profile = PX4 if prof is None else prof
        elif mtype == "COMMAND_ACK":
            tel.acks[msg.command] = (msg.result, t)
        elif mtype == "PARAM_VALUE":
            pid = msg.param_id
            if isinstance(pid, (bytes, bytearray)):
                pid = pid.split(b"\0", 1)[0].decode("ascii", "replace")
            tel.params[str(pid).rstrip("\0")] = (float(msg.param_value), t)
        elif self._wanted is _WANTED_FLIGHT:
            self._handle_flight(msg, mtype, t)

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
        t0 = time.monotonic()
        while self.tel.heartbeats == 0:
            if time.monotonic() - t0 > timeout_s:
                raise LinkError(f"{self.url}: no vehicle HEARTBEAT within {timeout_s:g} s")
            if stop is not None and stop():
                raise LinkError("stopped while waiting for the vehicle's HEARTBEAT")
            if time.monotonic() - self._t_hb_sent >= 0.25:  # faster than 1 Hz until found
                self.send_heartbeat()
            self.poll(wait_s=0.05)
        return self.autopilot or "generic"

    # ------------------------------------------------------------------ modes and arming
    def mode_is_offboard(self) -> bool:
        """The profile's offboard mode (PX4 OFFBOARD, ArduPilot GUIDED) from the latest HEARTBEAT.custom_mode."""
        return self.profile.is_offboard(self.tel.custom_mode)

    def mode_name(self) -> str:
        return self.profile.mode_name(self.tel.custom_mode)

    def set_mode(self, name: str, between=None) -> int:
        """DO_SET_MODE (176) to the profile's mode `name`: param1 = 1 (custom mode enabled), param2,
        param3 its numbers (PX4 main, sub mode; ArduPilot mode number). -> MAV_RESULT of the ACK."""
        return self.command_long(mavlink.MAV_CMD_DO_SET_MODE, self.profile.set_mode_params(name), between=between)

    def request_offboard(self, between=None) -> int:
        """DO_SET_MODE to the offboard mode (PX4 param2 = 6 OFFBOARD, ArduPilot param2 = 4 GUIDED)."""
        return self.set_mode(self.profile.offboard_mode, between=between)

    def arm(self, arm: bool = True, between=None) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM (400), param1 1 arm / 0 disarm. -> MAV_RESULT."""
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,), between=between)

    def wait_heartbeat_state(self, predicate, timeout_s: float = 3.0, between=None) -> bool:
        """Poll until predicate(self) holds on a HEARTBEAT received after now. `between()` runs
        each iteration (e.g. to keep streaming hold setpoints)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            self.poll(wait_s=0.02)
            if between is not None:
                between()
            if self.tel.t_heartbeat >= t0 and predicate(self):
                return True
        return False
