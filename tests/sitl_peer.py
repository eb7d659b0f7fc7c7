"""Test-side MAVLink peer for the SITL tests: pymavlink's mavutil over real UDP (not the SITL's
own codec), plus a hand-stepped in-process SITL so sim time is exact in assertions."""

from __future__ import annotations

import os
import time
from contextlib import contextmanager

os.environ["MAVLINK20"] = "1"

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from sitl.server import Sitl  # noqa: E402
from sitl.testing import free_udp_base  # noqa: E402

mavlink = mavutil.mavlink


class Peer:
    """A GCS-like client (sysid 255, compid 190 as MAVSDK uses) talking to one vehicle port."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190, key: bytes | None = None):
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                            source_component=compid, dialect="common")
        if key is not None:
            self.c.setup_signing(key, sign_outgoing=True)
        self.mav = self.c.mav
        self.got: list = []

    def raw(self, data: bytes) -> None:
        self.c.write(data)

    def drain(self) -> list:
        out = []
        while True:
            m = self.c.recv_msg()
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                out.append(m)
        self.got.extend(out)
        return out

    def of_type(self, name: str) -> list:
        self.drain()
        return [m for m in self.got if m.get_type() == name]

    def close(self) -> None:
        self.c.close()


def make_sitl(n: int = 2, p0=None, R0=None, **kw) -> Sitl:
    """A bound, hand-stepped Sitl on free ports (vehicles at distinct points, level, yaw 0)."""
    if p0 is None:
        p0 = np.column_stack([np.arange(n) * 3.0, np.zeros(n), np.full(n, -10.0)])
    if R0 is None:
        R0 = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    base = free_udp_base(n)
    s = Sitl.create(p0, R0, base_port=base, **kw)
    s.bind()
    return s


@contextmanager
def sitl_and_peers(n: int = 2, peers=(0,), **kw):
    """`make_sitl(n, **kw)` and one Peer per entry of `peers` (a vehicle index, or (index, key)
    for a signing peer); yields (sitl, peer, ...) and closes them all on exit, also on failure."""
    sitl = make_sitl(n, **kw)
    opened: list[Peer] = []
    try:
        for spec in peers:
            i, key = spec if isinstance(spec, tuple) else (spec, None)
            opened.append(Peer(sitl.base_port + i, key=key))
        yield (sitl, *opened)
    finally:
        for p in opened:
            p.close()
        sitl.close()


def run_for(sitl: Sitl, seconds: float) -> None:
    """Step the hand-stepped SITL through `seconds` of sim time (whole physics steps)."""
    for _ in range(int(round(seconds / sitl.world.dt))):
        sitl.step()


def pump(sitl: Sitl, quiet: float = 0.03, limit: float = 2.0) -> None:
    """Handle datagrams until none arrived for `quiet` s (no sim time passes)."""
    t_end = time.monotonic() + limit
    while time.monotonic() < t_end:
        before = sitl.stats.rx_datagrams
        sitl.poll(quiet)
        if sitl.stats.rx_datagrams == before:
            return


def settle(peer: Peer, sitl: Sitl, quiet: float = 0.03) -> list:
    """Pump the SITL and return what the peer received meanwhile."""
    pump(sitl, quiet)
    time.sleep(0.01)
    return peer.drain()


def command(peer: Peer, sitl: Sitl, cmd: int, *params: float, target: int = 1) -> int:
    """Send COMMAND_LONG, pump, return the COMMAND_ACK result addressed to us (or -1)."""
    p = list(params) + [0.0] * (7 - len(params))
    peer.mav.command_long_send(target, 1, cmd, 0, *p)
    for _ in range(20):
        for m in settle(peer, sitl):
            if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                assert (m.target_system, m.target_component) == (peer.mav.srcSystem, peer.mav.srcComponent)
                return m.result
    return -1


def velocity_sp(peer: Peer, frame: int, v, yaw_rate: float | None = None, target: int = 1, mask: int | None = None) -> None:
    if mask is None:
        mask = 3527 if yaw_rate is None else 1479
    peer.mav.set_position_target_local_ned_send(0, target, 1, frame, mask, 0, 0, 0, v[0], v[1], v[2], 0, 0, 0, 0,
                                                0.0 if yaw_rate is None else yaw_rate)


def rates_sp(peer: Peer, w, target: int = 1, mask: int = 128, thrust: float = 0.5) -> None:
    peer.mav.set_attitude_target_send(0, target, 1, mask, [1.0, 0.0, 0.0, 0.0], w[0], w[1], w[2], thrust)


def offboard(peer: Peer, sitl: Sitl, autopilot: str = "px4", target: int = 1) -> None:
    """Arm and enter OFFBOARD (px4) / GUIDED (ardupilot); asserts both ACCEPTED."""
    assert command(peer, sitl, 400, 1, target=target) == 0
    if autopilot == "px4":
        assert command(peer, sitl, 176, 1, 6, 0, target=target) == 0
    else:
        assert command(peer, sitl, 176, 1, 4, target=target) == 0
