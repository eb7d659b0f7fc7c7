"""MAVLink 2 signing attacks, each over real UDP against the stub and against the agent's link:

- a forged frame with the legitimate peer's stream id (link id, system, component), the signed
  flag, a far-future timestamp and a garbage signature must not lock that peer out (the
  signature is verified before the stream timestamp advances);
- a signed command captured on one vehicle's link and replayed to another vehicle is rejected
  (per-vehicle keys derived from the fleet secret);
- the key derivation is the documented HMAC-SHA256 construction.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import socket
import time

import pytest

from sitl_peer import command, make_sitl, mavlink, pump, sitl_and_peers
from swarm_bridge.mavlink_signing import KEY_LABEL, check_signature, derive_key

FLEET = bytes(range(100, 132))
FUTURE = 2**48 - 1  # the largest 48-bit signing timestamp


def _forged(frame: bytes, timestamp: int = FUTURE) -> bytes:
    """`frame` (signed) with its signature block replaced: same link id, a new timestamp, garbage
    signature. The CRC covers header and payload only, so the frame still passes its CRC."""
    assert frame[2] & 1, "needs a signed frame"
    return frame[:-13] + bytes([frame[-13]]) + timestamp.to_bytes(6, "little") + os.urandom(6)


def test_derived_key_is_the_documented_hmac_and_differs_per_vehicle():
    keys = [derive_key(FLEET, s) for s in range(1, 256)]
    assert keys[0] == hmac.new(FLEET, b"swarm-bridge mavlink key\x01", hashlib.sha256).digest()
    assert KEY_LABEL == b"swarm-bridge mavlink key"
    assert all(len(k) == 32 for k in keys) and len(set(keys)) == 255 and FLEET not in keys
    with pytest.raises(ValueError):
        derive_key(FLEET, 0)


def test_check_signature_verifies_before_advancing():
    """The unit: a garbage signature leaves the stream state untouched; pymavlink's own check
    (which stores first) is locked out by the same frame."""
    key = derive_key(FLEET, 1)
    tx = mavlink.MAVLink(None, 7, 191)
    tx.signing.secret_key, tx.signing.sign_outgoing, tx.signing.link_id = key, True, 0
    tx.signing.timestamp = 1_000_000
    good1 = bytearray(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(tx))
    good2 = bytearray(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(tx))
    forged = bytearray(_forged(bytes(good1)))
    for ours in (True, False):
        rx = mavlink.MAVLink(None, 1, 1)
        rx.signing.secret_key, rx.signing.timestamp = key, 1_000_000
        check = (lambda buf: check_signature(rx, buf, 7, 191)) if ours else (lambda buf: rx.check_signature(buf, 7, 191))
        assert check(good1)
        assert not check(forged)
        if ours:
            assert rx.signing.stream_timestamps[(0, 7, 191)] < FUTURE and rx.signing.timestamp < FUTURE
            assert check(good2)  # the real peer still gets through
            assert not check(good2)  # and its own replay does not
        else:
            assert not check(good2)  # pymavlink: locked out (why it is replaced)


def test_forged_signature_does_not_lock_a_peer_out_of_the_stub():
    # attacker: no key, only copies of what it saw on the wire
    with sitl_and_peers(2, [(0, derive_key(FLEET, 1)), 0], secret_key=FLEET) as (sitl, good, attacker):
        assert command(good, sitl, 511, 30, 1e5) == 0
        seen = good.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(good.mav)
        for _ in range(3):
            attacker.raw(_forged(seen))
        pump(sitl)
        assert sitl.fleet.vehicles[0].codec.stats.bad.get("signature") == 3
        assert not sitl.world.armed[0]
        assert command(good, sitl, 400, 1) == 0  # the legitimate peer is still heard
        assert sitl.world.armed[0]


def test_signed_command_replayed_to_another_vehicle_is_rejected():
    peers = [(0, derive_key(FLEET, 1)), (1, derive_key(FLEET, 2)), 1]
    with sitl_and_peers(2, peers, secret_key=FLEET) as (sitl, p0, p1, replayer):
        # broadcast ARM (target system 0: addressed to whoever receives it), captured on vehicle 0's link
        frame = p0.mav.command_long_encode(0, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(p0.mav)
        p0.raw(frame)
        pump(sitl)
        assert sitl.world.armed[0]
        replayer.raw(frame)
        pump(sitl)
        assert not sitl.world.armed[1]
        assert sitl.fleet.vehicles[1].codec.stats.bad.get("signature") == 1
        assert replayer.drain() == []  # not a client of vehicle 1 either
        assert command(p1, sitl, 400, 1, target=2) == 0 and sitl.world.armed[1]  # its own key works


def test_forged_signature_does_not_lock_the_vehicle_out_of_the_agent_link():
    """The agent's VehicleLink: a 'vehicle' socket sends signed HEARTBEATs; an attacker's forged
    copy with a far-future timestamp in between; later genuine heartbeats still count."""
    from swarm_bridge.mavlink_link import VehicleLink

    key = derive_key(FLEET, 3)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(2.0)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = mavlink.MAVLink(None, 3, 1)
    tx.signing.secret_key, tx.signing.sign_outgoing = key, True
    from sitl.mav import signing_timestamp_now

    tx.signing.timestamp = signing_timestamp_now()
    try:
        with VehicleLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", source_system=3, signing_key=key) as link:
            link.port.send_heartbeat()
            _, link_addr = vehicle.recvfrom(65535)  # where the link listens

            def hb() -> bytes:
                return mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(tx)

            vehicle.sendto(hb(), link_addr)
            _poll_until(link, lambda: link.tel.heartbeats == 1)
            attacker.sendto(_forged(hb()), link_addr)
            time.sleep(0.05)
            link.poll()
            assert link.tel.heartbeats == 1
            for k in range(3):
                vehicle.sendto(hb(), link_addr)
            _poll_until(link, lambda: link.tel.heartbeats == 4)
            assert link.mav.signing.badsig_count == 1
    finally:
        vehicle.close()
        attacker.close()


def _poll_until(link, cond, timeout: float = 3.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        link.poll(wait_s=0.02)
        if cond():
            return
    raise AssertionError("condition not reached")


def test_signing_command_prints_the_keys_swarm_sitl_uses(tmp_path):
    """`swarm-bridge signing` prints exactly the key the stub's vehicle of that system id verifies with."""
    import subprocess
    import sys

    kf = tmp_path / "fleet.key"
    kf.write_text(FLEET.hex() + "\n")
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "signing", "--signing-key-file", str(kf),
                        "--sysid", "1", "2"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    keys = [bytes.fromhex(line.split()[-1]) for line in r.stdout.splitlines()]
    sitl = make_sitl(2, secret_key=FLEET)
    try:
        assert keys == [v.codec.mav.signing.secret_key for v in sitl.fleet.vehicles]
        assert keys == [derive_key(FLEET, 1), derive_key(FLEET, 2)]
    finally:
        sitl.close()
