"""Property-based fuzz of the SITL over real UDP: every message type the stub handles, every
field drawn from its wire type's extremes (huge, NaN, inf, negative, out-of-range enums, every
target id), sent to a running multi-vehicle `swarm-sitl` process. Afterwards every vehicle must
still serve (a HEARTBEAT from each system id), the process must be alive, and no handler may
have raised (the `--stats` counter `handler_errors`, which a crash-guard would otherwise hide).

The strategies are built from the dialect's own field tables (`fieldnames`, `fieldtypes`,
`array_lengths`, `orders`), so a handler added to `sitl.autopilot._HANDLERS` is fuzzed with no test change.
Bounded in time: a fixed number of examples per flavour, one datagram each.
"""

from __future__ import annotations

import json
import math
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl.autopilot import _COMMANDS, _HANDLERS, _params
from sitl.mav import mavlink  # the dialect the stub speaks (common)
from sitl.testing import SitlProcess, free_udp_base

N_VEHICLES = 8  # cube8

_INT_RANGES = {
    "uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1), "int16_t": (-2**15, 2**15 - 1),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1),
}
_F32_MAX = 3.4028234663852886e38
# the values that broke autopilots before: huge finite floats (int conversions), NaN / inf,
# negatives, the small integers enums and ids use, and the edges of the integer types
_FLOAT_EXTREMES = [math.nan, math.inf, -math.inf, _F32_MAX, -_F32_MAX, 1e30, -1e30, 2.0**31, 2.0**63, 1e-45,
                   -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 4.0, 6.0, 30.0, 32.0, 148.0, 242.0, 21196.0, 1e6]
_PARAM_NAMES = sorted(set(_params("px4", 1, 2.0)) | set(_params("ardupilot", 1, 2.0)))


def _floats():
    return st.one_of(st.sampled_from(_FLOAT_EXTREMES), st.floats(width=32))


def _ints(lo: int, hi: int):
    edges = sorted(x for x in {lo, hi, -1, 0, 1, 2, 255, 256, hi // 2} if lo <= x <= hi)
    return st.one_of(st.sampled_from(edges), st.integers(lo, hi))


def _field(name: str, ftype: str, length: int):
    if ftype == "char":
        return st.one_of(st.sampled_from(_PARAM_NAMES).map(str.encode), st.binary(max_size=length or 1))
    if name == "command":
        return st.one_of(st.sampled_from(sorted(_COMMANDS)), _ints(0, 2**16 - 1))
    one = _floats() if ftype in ("float", "double") else _ints(*_INT_RANGES[ftype])
    return st.lists(one, min_size=length, max_size=length) if length else one


def _message(cls):
    lengths = [cls.array_lengths[w] for w in cls.orders]  # array_lengths is in wire order
    fields = [_field(n, t, L) for n, t, L in zip(cls.fieldnames, cls.fieldtypes, lengths)]
    return st.tuples(*fields).map(lambda values: cls(*values))


def _command(cls):
    """COMMAND_LONG / COMMAND_INT of a command the stub implements, every float param an extreme."""
    values = {"command": st.sampled_from(sorted(_COMMANDS))}
    for n in cls.fieldnames:
        if n.startswith("param") or n == "z":
            values[n] = st.sampled_from(_FLOAT_EXTREMES)
    lengths = [cls.array_lengths[w] for w in cls.orders]
    fields = [values[n] if n in values else _field(n, t, L) for n, t, L in zip(cls.fieldnames, cls.fieldtypes, lengths)]
    return st.tuples(*fields).map(lambda v: cls(*v))


_CLASSES = [mavlink.mavlink_map[msg_id] for msg_id in sorted(_HANDLERS)]
# every handled message with any field values, plus commands the stub implements with extreme
# parameters (drawn uniformly, a random COMMAND_LONG rarely names an implemented command)
_MESSAGES = st.one_of(*[_message(c) for c in _CLASSES],
                      *[_command(mavlink.mavlink_map[k]) for k in (75, 76) for _ in range(3)])


def _aimed(msg, vehicle: int, aim: int):
    """Most messages addressed to the vehicle (or broadcast) so they reach its handlers; the rest
    keep their drawn target ids (every id, also other vehicles' and invalid components)."""
    if aim and hasattr(msg, "target_system"):
        msg.target_system = vehicle + 1 if aim == 1 else 0
        if hasattr(msg, "target_component"):
            msg.target_component = aim - 1
    return msg


class _Sender:
    """Raw UDP: pymavlink frames (a GCS 255/190) to any vehicle's port."""

    def __init__(self, base: int):
        self.base = base
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.sent = 0

    def send(self, vehicle: int, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.base + vehicle))
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sent += 1

    def close(self) -> None:
        self.sock.close()


def _heartbeats_from_all(base: int, timeout: float = 5.0) -> set[int]:
    """System ids of the vehicles that answer a fresh client with a HEARTBEAT within `timeout`."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    mav = mavlink.MAVLink(None, 254, 190)
    mav.robust_parsing = True
    seen: set[int] = set()
    try:
        hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        t_end = time.monotonic() + timeout
        t_hb = -math.inf
        while time.monotonic() < t_end and len(seen) < N_VEHICLES:
            if time.monotonic() - t_hb > 0.5:
                for k in range(N_VEHICLES):
                    sock.sendto(hb.pack(mav), ("127.0.0.1", base + k))
                t_hb = time.monotonic()
            try:
                data, _ = sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT":
                    seen.add(m.get_srcSystem())
    finally:
        sock.close()
    return seen


FLAVOURS = [("px4", "rigid-body"), ("ardupilot", "multirotor")]


@pytest.fixture(scope="module", params=FLAVOURS, ids=lambda f: "-".join(f))
def sitl(request):
    autopilot, airframe = request.param
    base = free_udp_base(N_VEHICLES)
    with SitlProcess("cube8", "--base-port", str(base), "--autopilot", autopilot, "--airframe", airframe,
                     "--stats") as sp:
        sender = _Sender(base)
        try:
            assert _heartbeats_from_all(base) == set(range(1, N_VEHICLES + 1))
            yield sp, sender
        finally:
            sender.close()


@pytest.mark.timeout(240)
def test_fuzzed_messages_keep_every_vehicle_serving(sitl):
    sp, sender = sitl

    @settings(max_examples=1500, deadline=None, database=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(vehicle=st.integers(0, N_VEHICLES - 1), msg=_MESSAGES, aim=st.integers(0, 2))
    def fuzz(vehicle, msg, aim):
        sender.send(vehicle, _aimed(msg, vehicle, aim))
        if sender.sent % 25 == 0:
            time.sleep(0.02)  # let the SITL drain: the point is every message handled, not a flood
            assert sp.proc.poll() is None, sp.stderr_text

    fuzz()
    time.sleep(0.2)
    assert sp.proc.poll() is None, sp.stderr_text
    got = _heartbeats_from_all(sender.base, timeout=10.0)
    assert got == set(range(1, N_VEHICLES + 1)), (sorted(got), sp.stderr_text)
    rc = sp.stop()
    assert rc == 0 and "Traceback" not in sp.stderr_text, sp.stderr_text
    stats = json.loads(sp.stderr_text.strip().splitlines()[-1])
    assert stats["handler_errors"] == 0, stats
