"""`TelemetryLink`: one vehicle's MAVLink telemetry as a ground station (system 255, component 190)
sees it: GLOBAL_POSITION_INT, ATTITUDE_QUATERNION and HOME_POSITION at the rates it asks for.
"""

from __future__ import annotations

import math
import time

from .mavlink_fast import rx_record_class, split_frames
from .mavlink_link import mavlink, use_mavlink2


GCS_SYSID, GCS_COMPID = 255, 190  # MAVLink's usual ground-station ids (QGroundControl, MAVSDK)
_MSG_GPI, _MSG_ATTQ, _MSG_HOME = 33, 31, 242
# the two streams read at 50 Hz per vehicle, read without pymavlink's objects on UDP links: msg id ->
# (payload struct, crc_extra byte) for split_frames, and the record type (rx_record_class: the
# fields and header pymavlink's decode gives, by the same names)
_FAST_CLASSES = (mavlink.MAVLink_global_position_int_message, mavlink.MAVLink_attitude_quaternion_message)
_FAST_RX = {c.id: (c.unpacker, bytes((c.crc_extra,))) for c in _FAST_CLASSES}
_RX_RECORD = {c.id: rx_record_class(c) for c in _FAST_CLASSES}
_new_tuple = tuple.__new__
# the other messages this link reads (HEARTBEAT, COMMAND_ACK, HOME_POSITION): frames of any other id
# are skipped before their CRC and decode
_WANTED = frozenset({0, 77, _MSG_HOME})


class TelemetryLink:
    """One vehicle's MAVLink link, as a ground station (255/190): 1 Hz HEARTBEAT (MAV_TYPE_GCS),
    streams asked for with MAV_CMD_SET_MESSAGE_INTERVAL (re-asked until acknowledged, and again when
    a stream arrives at less than half its rate: on a link shared with another client, the stub's
    UDP port for one, that client's own request sets the rate for both), HOME_POSITION asked for
    with MAV_CMD_REQUEST_MESSAGE until it arrives. `poll()` -> the decoded messages."""

    RATE_CHECK_S = 2.0  # window over which an acknowledged stream's rate is checked

    def __init__(self, url: str, rates_hz: dict[int, float]) -> None:
        self.url = url
        self.rates_hz = dict(rates_hz)
        self.conn = None
        self._udp = None  # the socket of a UDP link (read datagram by datagram)
        self._tcp = None  # the socket of a TCP link (read as a byte stream, frames split here)
        self._tail = b""  # a TCP link's bytes of a frame not complete yet
        self.target_system = 0
        self.target_component = 0
        self.acked: set[int] = set()
        self.home_seen = False
        self._t_hb = -math.inf
        self._t_req = -math.inf
        self._t_open_try = -math.inf
        self.open_error: str | None = None
        self.received = 0
        self.bad_data = 0
        self.rate_reasserts = 0  # streams asked for again because they arrived too slowly
        self._count: dict[int, int] = {k: 0 for k in self.rates_hz}
        self._t_rate = -math.inf
        self._checked: set[int] = set()

    def open(self, now: float) -> bool:
        """Try to open (a TCP port may not be up yet: retried every second). -> open."""
        if self.conn is not None:
            return True
        if now - self._t_open_try < 1.0:
            return False
        self._t_open_try = now
        try:
            mavutil = use_mavlink2()
            self.conn = mavutil.mavlink_connection(self.url, source_system=GCS_SYSID, source_component=GCS_COMPID,
                                                   dialect="common", autoreconnect=False)
            self.conn.mav.robust_parsing = True
            self._udp = self.conn.port if isinstance(self.conn, mavutil.mavudp) else None
            self._tcp = self.conn.port if isinstance(self.conn, mavutil.mavtcp) else None
            self._tail = b""
            self.open_error = None
        except Exception as e:  # refused TCP, bad URL: pymavlink raises bare OS / Value errors
            self.open_error = f"{type(e).__name__}: {e}"
            self.conn = None
        return self.conn is not None

    def fileno(self) -> int | None:
        fd = getattr(self.conn, "fd", None) if self.conn is not None else None
        return fd if isinstance(fd, int) and fd >= 0 else None

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass
            self.conn = None
            self._udp = self._tcp = None

    def service(self, now: float) -> None:
        """Heartbeat and (re)requests; call every loop (cheap when nothing is due)."""
        c = self.conn
        if c is None:
            return
        try:
            if now - self._t_hb >= 1.0 or (not self.target_system and now - self._t_hb >= 0.25):
                c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
                self._t_hb = now
            if now - self._t_rate >= self.RATE_CHECK_S:
                for msg_id in self._checked:  # acknowledged for the whole window
                    hz = self.rates_hz[msg_id]
                    if msg_id in self.acked and hz >= 2.0 and self._count[msg_id] < 0.5 * hz * (now - self._t_rate):
                        self.acked.discard(msg_id)
                        self.rate_reasserts += 1
                self._count = dict.fromkeys(self.rates_hz, 0)
                self._checked = set(self.acked)
                self._t_rate = now
            if self.target_system and now - self._t_req >= 1.0:
                self._t_req = now
                for msg_id, hz in self.rates_hz.items():
                    if msg_id not in self.acked:
                        c.mav.command_long_send(self.target_system, self.target_component,
                                                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(msg_id), 1e6 / hz,
                                                0, 0, 0, 0, 0)
                if not self.home_seen:
                    c.mav.command_long_send(self.target_system, self.target_component,
                                            mavlink.MAV_CMD_REQUEST_MESSAGE, 0, float(_MSG_HOME), 0, 0, 0, 0, 0, 0)
        except OSError:
            pass  # a TCP peer gone or a UDP port not there yet: the heartbeat retries

    def poll(self) -> list:
        """Everything pending, decoded (the vehicle's messages; HEARTBEATs, COMMAND_ACKs and
        BAD_DATA are handled here). UDP links are read datagram by datagram, TCP links as a stream
        cut into whole frames (a partial one kept for the next read; from a byte that does not
        start a MAVLink 2 frame on, pymavlink's parser reads until it holds nothing): the unsigned
        GLOBAL_POSITION_INT / ATTITUDE_QUATERNION frames (the 50 Hz streams) into records
        (mavlink_fast: pymavlink's length and CRC checks, the same fields by the same names), the
        HEARTBEAT / COMMAND_ACK / HOME_POSITION frames and anything unparseable by pymavlink,
        before the records of the same datagram; frames of other messages are skipped unread."""
        out = []
        c = self.conn
        if c is None:
            return out
        if self._udp is not None:
            self._poll_udp(c, out)
            return out
        if self._tcp is not None:
            self._poll_tcp(c, out)
            return out
        for _ in range(10000):
            try:
                m = c.recv_msg()
            except (OSError, ConnectionError):
                break
            if m is None:
                break
            self._accept(m, out)
        return out

    def _poll_udp(self, c, out: list) -> None:
        sock, server, mav = self._udp, c.udp_server, c.mav
        for _ in range(10000):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ECONNREFUSED from an earlier send to a port not up yet, etc.
                break
            if server:  # udpin: replies go to every client heard (as mavudp.recv does)
                c.clients.add(addr)
                c.clients_last_alive[addr] = time.time()
            self._frames(data, mav, out)

    def _poll_tcp(self, c, out: list) -> None:
        mav = c.mav
        for _ in range(10000):
            try:
                data = self._tcp.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # reset by the peer: as recv_msg, the next poll tries again
                break
            if not data:  # EOF: pymavlink's handling (it reconnects)
                try:
                    c.handle_eof()
                except OSError:
                    pass
                self._tcp, self._tail = c.port, b""
                break
            if mav.buf_len():  # pymavlink holds part of a frame: it reads on until it holds none
                self._parse(mav, data, out)
                continue
            buf = self._tail + data if self._tail else data
            k, n = 0, len(buf)
            while k + 10 <= n and buf[k] == 0xFD:  # whole MAVLink 2 frames
                size = 12 + buf[k + 1] + (13 if buf[k + 2] & 1 else 0)
                if k + size > n:
                    break
                k += size
            if k < n and buf[k] != 0xFD:  # not a MAVLink 2 frame start: pymavlink from there
                self._tail, tail_for_pymavlink = b"", buf[k:]
            else:
                self._tail, tail_for_pymavlink = buf[k:], b""
            if k:
                self._frames(buf[:k], mav, out)
            if tail_for_pymavlink:
                self._parse(mav, tail_for_pymavlink, out)

    def _frames(self, data: bytes, mav, out: list) -> None:
        """Whole frames: the 50 Hz streams into records, HEARTBEAT / COMMAND_ACK / HOME_POSITION and
        what does not parse through pymavlink (first), others skipped."""
        starts: list[int] = []
        fast, rest, bad = split_frames(data, _WANTED, _FAST_RX, starts)
        self.bad_data += bad  # a 50 Hz frame with a bad CRC (pymavlink's BAD_DATA)
        if rest:
            self._parse(mav, rest, out)
        for (msg_id, sysid, compid, fields), k in zip(fast, starts):
            self._accept(_new_tuple(_RX_RECORD[msg_id], fields + (data[k + 4], sysid, compid)), out)

    def _parse(self, mav, data: bytes, out: list) -> None:
        try:
            msgs = mav.parse_buffer(data) or ()
        except Exception:  # robust_parsing returns BAD_DATA; anything else is counted too
            self.bad_data += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            return
        for m in msgs:
            self._accept(m, out)

    def _accept(self, m, out: list) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            self.bad_data += 1
            return
        self.received += 1
        if t == "HEARTBEAT":
            if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID or m.type == mavlink.MAV_TYPE_GCS:
                return  # a GCS or companion on a shared link, not the vehicle
            if not self.target_system:
                self.target_system, self.target_component = m.get_srcSystem(), m.get_srcComponent()
            return
        if self.target_system and m.get_srcSystem() != self.target_system:
            return
        if t == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and m.result == 0:
            # an ACK does not say which message: count the requests acknowledged in order
            pending = [k for k in self.rates_hz if k not in self.acked]
            if pending:
                self.acked.add(pending[0])
            return
        if t == "HOME_POSITION":
            self.home_seen = True
        msg_id = m.get_msgId()
        if msg_id in self._count:
            self._count[msg_id] += 1
        out.append(m)
