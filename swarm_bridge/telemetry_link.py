"""`TelemetryLink`: one vehicle's MAVLink telemetry as a ground station (system 255, component 190)
sees it: GLOBAL_POSITION_INT, ATTITUDE_QUATERNION and HOME_POSITION at the rates it asks for.
"""

from __future__ import annotations

import math

from .mavlink_link import mavlink, use_mavlink2


GCS_SYSID, GCS_COMPID = 255, 190  # MAVLink's usual ground-station ids (QGroundControl, MAVSDK)
_MSG_GPI, _MSG_ATTQ, _MSG_HOME = 33, 31, 242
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
            self.conn = use_mavlink2().mavlink_connection(self.url, source_system=GCS_SYSID, source_component=GCS_COMPID,
                                                   dialect="common", autoreconnect=False)
            self.conn.mav.robust_parsing = True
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
        out = []
        c = self.conn
        if c is None:
            return out
        for _ in range(10000):
            try:
                m = c.recv_msg()
            except (OSError, ConnectionError):
                break
            if m is None:
                break
            t = m.get_type()
            if t == "BAD_DATA":
                self.bad_data += 1
                continue
            self.received += 1
            if t == "HEARTBEAT":
                if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID or m.type == mavlink.MAV_TYPE_GCS:
                    continue  # a GCS or companion on a shared link, not the vehicle
                if not self.target_system:
                    self.target_system, self.target_component = m.get_srcSystem(), m.get_srcComponent()
                continue
            if self.target_system and m.get_srcSystem() != self.target_system:
                continue
            if t == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and m.result == 0:
                # an ACK does not say which message: count the requests acknowledged in order
                pending = [k for k in self.rates_hz if k not in self.acked]
                if pending:
                    self.acked.add(pending[0])
                continue
            if t == "HOME_POSITION":
                self.home_seen = True
            msg_id = m.get_msgId()
            if msg_id in self._count:
                self._count[msg_id] += 1
            out.append(m)
        return out
