"""RTK-grade GNSS for PX4 SIH vehicles, from SIH's own ground truth (HIL_STATE_QUATERNION -> HIL_GPS).

    python -m sitl.px4_gnss --instance K [--instance K ...] [--accuracy-m 0.02] [--rate-hz 25]

Why a rehearsal of PX4 SIH needs it: PX4 v1.16.2's SIH adds, whenever its motors produce thrust,
accelerometer noise of (0.5, 1.7, 1.4) m/s^2 and gyro noise of (0.14, 0.07, 0.03) rad/s (1 sigma,
body x, y, z) to every 4 ms IMU sample, and its GPS model (sensor_gps_sim) reports 0.9 m and
0.4 m/s accuracy, which EKF2 takes as its measurement noise. With both, EKF2's tilt drifts by
30-50 mrad and its heading by several degrees, the velocity loop closes on that estimate, and a
vehicle told to hold a position wanders 0.4-0.6 m about it (docs/flying.md, "PX4 SIH: what limits
the formation"). A formation held to bearing errors of 0.01 on 2.6 m spacings needs each vehicle
to hold its place to about 2.6 cm: in the field that is an RTK receiver (or motion capture), and
this process plays that receiver for SIH.

For PX4 instance K (MAVLink system K + 1, set by PX4's startup script) it binds
127.0.0.1:19410 + K, where SIH's MAVLink link (PX4 port 19450 + K, mode "custom") streams
HIL_STATE_QUATERNION, SIH's ground truth (vehicle_*_groundtruth). It asks for that stream at
`--rate-hz` and stops HIL_ACTUATOR_CONTROLS there (MAV_CMD_SET_MESSAGE_INTERVAL, re-asked every
second until both are acknowledged), and answers every HIL_STATE_QUATERNION with a HIL_GPS fix
(3D, 16 satellites) of the same position and velocity, eph = epv = `--accuracy-m`: 1e-7 deg,
1 mm and 1 cm/s, the messages' resolution, are its only error. PX4 takes HIL_GPS outside HIL mode
only with MAV_USEHILGPS = 1 and from its own system id; the vehicle's sensor_gps_sim must be off
(the PX4 parameters: swarm_bridge/autopilot_sitl.py, PX4_RTK_PARAMS).

Prints `px4-gnss: ready instances=K,...` once bound; SIGINT/SIGTERM end it (exit 0) after a
`px4-gnss: counters {...}` JSON line (per instance: truth messages read, fixes sent, requests
sent, datagrams dropped). A bad flag or a port in use: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

from .mav import Codec, mavlink

__all__ = ["GnssRelay", "main", "truth_port", "px4_port"]

READY = "px4-gnss: ready"
MSG_HIL_STATE_QUATERNION = 115
MSG_HIL_ACTUATOR_CONTROLS = 93
COMPONENT = 220  # MAV_COMP_ID_GPS


TRUTH_BASE, PX4_BASE = 19410, 19450  # PX4's px4-rc.mavlink: SIH link remote / local port of instance 0


def truth_port(k: int, base: int = TRUTH_BASE) -> int:
    """Where PX4 instance k's SIH link sends (its remote port)."""
    return base + k


def px4_port(k: int, base: int = PX4_BASE) -> int:
    """Where PX4 instance k's SIH link listens."""
    return base + k


@dataclass
class _Vehicle:
    k: int
    sock: socket.socket
    codec: Codec
    truth: int = 0
    fixes: int = 0
    requests: int = 0
    dropped: int = 0
    acks: set = field(default_factory=set)
    t_request: float = -math.inf


class GnssRelay:
    """One socket per PX4 instance; `with GnssRelay(ks) as g: g.run(stop_event)`."""

    def __init__(self, instances: list[int], accuracy_m: float = 0.02, rate_hz: float = 25.0,
                 truth_base: int = TRUTH_BASE, px4_base: int = PX4_BASE) -> None:
        self.instances = list(instances)
        self.truth_base, self.px4_base = truth_base, px4_base
        self.accuracy_cm = max(1, int(round(accuracy_m * 100)))
        self.rate_hz = float(rate_hz)
        self.vehicles: list[_Vehicle] = []

    def __enter__(self) -> "GnssRelay":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        try:
            for k in self.instances:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setblocking(False)
                s.bind(("127.0.0.1", truth_port(k, self.truth_base)))
                self.vehicles.append(_Vehicle(k, s, Codec(k + 1, COMPONENT)))
        except OSError:
            self.close()
            raise

    def close(self) -> None:
        for v in self.vehicles:
            v.sock.close()

    def _send(self, v: _Vehicle, msg) -> None:
        try:
            v.sock.sendto(v.codec.encode(msg), ("127.0.0.1", px4_port(v.k, self.px4_base)))
        except OSError:
            pass  # PX4 not up yet (ICMP port unreachable): the next request retries

    def service(self, now: float) -> None:
        """The stream requests, every second until both are acknowledged. (No HEARTBEAT: PX4's link
        sends to its fixed remote port without one, and a heartbeat of the vehicle's own system id
        would be one more onboard component for its commander to watch.)"""
        for v in self.vehicles:
            if len(v.acks) < 2 and now - v.t_request >= 1.0:
                v.t_request = now
                v.acks.clear()
                for msg_id, interval_us in ((MSG_HIL_STATE_QUATERNION, 1e6 / self.rate_hz), (MSG_HIL_ACTUATOR_CONTROLS, -1)):
                    self._send(v, mavlink.MAVLink_command_long_message(
                        v.k + 1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us, 0, 0, 0, 0, 0))
                    v.requests += 1

    def _fix(self, v: _Vehicle, m) -> None:
        """HIL_GPS of the truth in HIL_STATE_QUATERNION m (lat/lon 1e-7 deg, alt mm, v cm/s NED)."""
        v.truth += 1
        self._send(v, mavlink.MAVLink_hil_gps_message(
            int(time.time() * 1e6), 3, m.lat, m.lon, m.alt, self.accuracy_cm, self.accuracy_cm,
            min(65534, int(round(math.hypot(m.vx, m.vy)))), m.vx, m.vy, m.vz, 65535, 16))
        v.fixes += 1

    def read(self, v: _Vehicle) -> None:
        for _ in range(1000):
            try:
                data = v.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                v.dropped += 1
                return
            for m in v.codec.parse_datagram(data):
                if m.get_srcSystem() != v.k + 1:
                    continue
                mid = m.get_msgId()
                if mid == MSG_HIL_STATE_QUATERNION:
                    self._fix(v, m)
                elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    if m.result == mavlink.MAV_RESULT_ACCEPTED:
                        v.acks.add(len(v.acks))

    def run(self, stop: threading.Event) -> None:
        by_fd = {v.sock.fileno(): v for v in self.vehicles}
        while not stop.is_set():
            self.service(time.monotonic())
            try:
                ready, _, _ = select.select(list(by_fd), [], [], 0.2)
            except (OSError, ValueError):
                ready = []
            for fd in ready:
                self.read(by_fd[fd])

    def counters(self) -> dict:
        return {str(v.k): {"truth": v.truth, "fixes": v.fixes, "requests": v.requests, "dropped": v.dropped}
                for v in self.vehicles}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sitl.px4_gnss", description=__doc__.split("\n\n")[0])
    p.add_argument("--instance", type=int, action="append", required=True, help="PX4 instance number (repeat)")
    p.add_argument("--accuracy-m", type=float, default=0.02, help="reported eph = epv (m)")
    # 25 Hz: the stream's own rate in PX4's startup script; each fix costs PX4 a GPS fusion, and a
    # starved lockstep SIH falls behind the wall clock
    p.add_argument("--rate-hz", type=float, default=25.0, help="HIL_STATE_QUATERNION rate asked for (Hz)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    bad = [k for k in a.instance if not 0 <= k <= 9]
    if bad:
        print(f"px4-gnss: --instance {bad[0]}: must be 0..9", file=sys.stderr)
        return 2
    if not (math.isfinite(a.accuracy_m) and 0 < a.accuracy_m < 600):
        print(f"px4-gnss: --accuracy-m: must be in (0, 600) m, got {a.accuracy_m:g}", file=sys.stderr)
        return 2
    if not (math.isfinite(a.rate_hz) and 0 < a.rate_hz <= 250):
        print(f"px4-gnss: --rate-hz: must be in (0, 250], got {a.rate_hz:g}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    relay = GnssRelay(a.instance, a.accuracy_m, a.rate_hz)
    try:
        relay.start()
    except OSError as e:
        print(f"px4-gnss: cannot bind a truth port ({', '.join(str(truth_port(k)) for k in a.instance)}): "
              f"{e.strerror or e}", file=sys.stderr)
        return 2
    try:
        print(f"{READY} instances={','.join(map(str, a.instance))}", flush=True)
        relay.run(stop)
    finally:
        print("px4-gnss: counters " + json.dumps(relay.counters(), separators=(",", ":")), flush=True)
        relay.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
