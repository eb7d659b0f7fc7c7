"""The connection to one vehicle: pymavlink set up, the connection opened (signed or not), frames
sent, our own HEARTBEAT and boot clock.

Our identity is an onboard controller: HEARTBEAT type MAV_TYPE_ONBOARD_CONTROLLER (18), autopilot
INVALID (8), component MAV_COMP_ID_ONBOARD_COMPUTER (191); the system id becomes the vehicle's once
its HEARTBEAT is seen (`receiver.Receiver` sets `mav.srcSystem`).
"""

from __future__ import annotations

import math
import os
import time

from pymavlink.dialects.v20 import common as mavlink  # message classes, MAV_* constants

from swarm_bridge.errors import UserError
from swarm_bridge.mavlink_fast import frame_of, pack_frame
from swarm_bridge.mavlink_signing import use_verified_signing

__all__ = ["use_mavlink2", "LinkError", "MavPort", "COMP_ID_ONBOARD_COMPUTER"]

COMP_ID_ONBOARD_COMPUTER = 191  # MAV_COMP_ID_ONBOARD_COMPUTER


def use_mavlink2():
    """pymavlink's `mavutil` set to MAVLink 2 framing (MAVLINK20=1, read by its connections) and
    the `common` dialect. Process-wide settings: called by the code that opens a connection,
    never at import. -> the mavutil module."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil  # its import sets MAVLINK_DIALECT (default 'all') and that dialect

    if mavutil.mavlink is not mavlink:
        mavutil.set_dialect("common")
    return mavutil


class LinkError(Exception):
    """A MAVLink operation failed (no heartbeat, command refused, mode not confirmed)."""


class MavPort:
    """One pymavlink connection and what goes out of it.

    url: any pymavlink connection string (`udpout:127.0.0.1:14540`, `udpin:0.0.0.0:14540`,
    `/dev/ttyACM0`, `serial:/dev/ttyUSB0:921600`). signing_key: this link's own 32-byte key
    (for a vehicle of a fleet: `mavlink_signing.derive_key(fleet_secret, sysid)`); None: unsigned.
    Times are monotonic seconds (ours; never `time.time()`).
    """

    def __init__(self, url: str, source_system: int = 1, signing_key: bytes | None = None,
                 heartbeat_period_s: float = 1.0) -> None:
        self.url = url
        self.mavutil = mavutil = use_mavlink2()
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                                   source_component=COMP_ID_ONBOARD_COMPUTER,
                                                   dialect="common", autoreconnect=False)
        except Exception as e:  # pymavlink raises bare OSError/SerialException/ValueError on bad URLs
            raise UserError(f"--mavlink {url}: cannot open: {e}") from None
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        self.udp = self.conn.port if isinstance(self.conn, mavutil.mavudp) else None
        self.signing = signing_key is not None
        if signing_key is not None:
            # link_id 0, timestamps from our wall clock (pymavlink's default); unsigned input refused
            self.mav.signing.sign_outgoing = True
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
            use_verified_signing(self.mav)  # verify before advancing the stream timestamp
        self.heartbeat_period_s = heartbeat_period_s
        self.t_heartbeat_sent = -math.inf
        self.t_open = time.monotonic()
        self.sent = 0

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass

    def fileno(self) -> int | None:
        if isinstance(self.conn, self.mavutil.mavtcp) and self.conn.port is None:
            return None  # the peer closed the TCP connection (pymavlink dropped the socket)
        fd = getattr(self.conn, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def time_boot_ms(self) -> int:
        """Our own boot time for outgoing time_boot_ms fields (u32 wrap)."""
        return int((time.monotonic() - self.t_open) * 1000.0) & 0xFFFFFFFF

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

    def send_payloads(self, payloads) -> bool:
        """`send_batch` for messages given as (msg id, full payload bytes) pairs (setpoint_messages'
        `setpoint_payloads`): framed here, one write. False, and nothing sent, on a signed link
        (pymavlink signs message objects: use send_batch)."""
        if self.signing:
            return False
        mav = self.mav
        seq, sysid, compid = mav.seq, mav.srcSystem, mav.srcComponent
        frames = []
        for msg_id, payload in payloads:
            frames.append(pack_frame(msg_id, payload, seq, sysid, compid))
            seq = (seq + 1) % 256
        mav.seq = seq
        buf = b"".join(frames)
        mav.total_packets_sent += len(frames)
        mav.total_bytes_sent += len(buf)
        mav.file.write(buf)
        self.sent += len(frames)
        return True

    def send_heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                mavlink.MAV_STATE_ACTIVE)
        self.t_heartbeat_sent = time.monotonic()

    def heartbeat_due(self, now: float | None = None) -> None:
        """Send our 1 Hz HEARTBEAT if its period has elapsed."""
        now = time.monotonic() if now is None else now
        if now - self.t_heartbeat_sent >= self.heartbeat_period_s:
            self.send_heartbeat()
