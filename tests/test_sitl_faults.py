"""Bad input and security, each with a real UDP peer: NaN/inf, unknown frames and type masks
are ignored, counted and reported once; random bytes, truncated frames and bad CRCs change
nothing; MAVLink 2 signing required with a key; user errors exit 2 with one line; SIGTERM and
SIGINT stop the process within a second."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from sitl.mav import SigningKeyError, derive_key
from swarm_bridge.mavlink_signing import read_key_file as load_signing_key
from sitl.testing import SitlProcess, free_udp_base, sitl_command
from sitl_peer import Peer, command, mavlink, offboard, pump, rates_sp, run_for, settle, sitl_and_peers, velocity_sp

DT = 0.005
KEY = bytes(range(32))


def test_nan_inf_frame_and_mask_rejected_counted_reported_once():
    with sitl_and_peers(2) as (sitl, peer):
        v_ok = (0.5, 0.25, -0.125)  # exact in float32
        velocity_sp(peer, 1, v_ok)
        pump(sitl)
        offboard(peer, sitl)
        peer.got.clear()
        for v in [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf)]:
            velocity_sp(peer, 1, v)
        velocity_sp(peer, 1, (1, 0, 0), yaw_rate=math.nan)
        rates_sp(peer, (0.1, math.nan, 0.0))
        for frame in (9, 20, 21, 99):  # PX4: only 1, 8, 12 (rigid-body)
            velocity_sp(peer, frame, (1, 0, 0))
        for mask in (0b110111111000, 0b110000000000, 3527 & ~0x38 | 0x8, 3527 & ~0x1C0, 3527 | 0x200):
            velocity_sp(peer, 1, (1, 0, 0), mask=mask)  # position / all / partial velocity / accel / force
        rates_sp(peer, (0.1, 0.1, 0.1), mask=0)  # attitude not ignored
        rates_sp(peer, (0.1, 0.1, 0.1), mask=128 | 1)  # a rate ignored
        settle(peer, sitl)
        veh = sitl.fleet.vehicles[0]
        assert veh.bad_setpoints == {"nan": 5, "frame": 4, "type_mask": 7}
        np.testing.assert_array_equal(sitl.world.cmd_v[0], v_ok)  # last valid command kept
        assert sitl.world.cmd_w_mode[0] == 0
        run_for(sitl, 0.5)
        texts = [m.text for m in peer.of_type("STATUSTEXT")]
        assert sorted(texts) == sorted(["setpoint ignored: NaN/inf in a used field",
                                        "setpoint ignored: unsupported coordinate_frame",
                                        "setpoint ignored: unsupported type_mask"])
        np.testing.assert_allclose(sitl.world.v_ned[0], v_ok)
        # NaN in ignored fields is fine (velocity-only: position and yaw are ignored)
        peer.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3527, math.nan, math.nan, math.nan, 0.25, 0, 0,
                                                    math.nan, math.nan, math.nan, math.nan, math.nan)
        pump(sitl)
        assert sum(veh.bad_setpoints.values()) == 16
        np.testing.assert_array_equal(sitl.world.cmd_v[0], [0.25, 0, 0])


def _frames(peer: Peer, rng) -> list[bytes]:
    """Valid setpoint frames, then corrupted variants of them."""
    mav = peer.mav
    good = mav.set_position_target_local_ned_encode(0, 1, 1, 1, 3527, 0, 0, 0, 0.5, -0.25, 0, 0, 0, 0, 0, 0).pack(mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0x5A
    bad_payload = bytearray(good)
    bad_payload[12] ^= 0x01  # a bit flipped in the payload: CRC no longer matches
    truncated = good[: len(good) // 2]
    long_header = bytes([0xFD, 250, 0, 0, 0, 255, 190, 84, 0, 0]) + bytes(20)  # claims 250 bytes
    garbage = [rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes() for _ in range(60)]
    return [bytes(bad_crc), bytes(bad_payload), truncated, long_header] + garbage


def test_random_bytes_truncated_and_bad_crc_change_nothing():
    rng = np.random.default_rng(7)
    # same start: same float rounding
    with sitl_and_peers(2, (0, 1), p0=np.array([[0.0, 0.0, -10.0]] * 2)) as (sitl, p0, p1):
        for peer in (p0, p1):
            peer.mav.set_position_target_local_ned_send(0, peer is p0 and 1 or 2, 1, 1, 3527, 0, 0, 0, 0.5, -0.25, 0, 0, 0, 0, 0, 0)
        pump(sitl)
        offboard(p0, sitl)
        p1.mav.command_long_send(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        p1.mav.command_long_send(2, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
        pump(sitl)
        bad = _frames(p0, rng)
        for k in range(40):
            for f in bad[k % 4: k % 4 + 1] + bad[4 + k: 5 + k]:
                p0.raw(f)
            # the long header must not swallow the next datagram's frame
            p0.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3527, 0, 0, 0, 0.5, -0.25, 0, 0, 0, 0, 0, 0)
            p1.mav.set_position_target_local_ned_send(0, 2, 1, 1, 3527, 0, 0, 0, 0.5, -0.25, 0, 0, 0, 0, 0, 0)
            pump(sitl, quiet=0.005)
            sitl.step()
        w = sitl.world
        np.testing.assert_array_equal(w.p_ned[0], w.p_ned[1])  # the vehicle under attack moved exactly like the other
        assert w.p_ned[0, 0] > 0.09
        assert sitl.fleet.vehicles[0].mode == sitl.fleet.vehicles[1].mode == "OFFBOARD"
        st = sitl.fleet.vehicles[0].codec.stats
        assert st.bad.get("crc", 0) >= 20 and st.bad.get("truncated", 0) >= 10 and st.bad_total >= 40
        assert sitl.fleet.vehicles[1].codec.stats.bad_total == 0
        assert sitl.fleet.vehicles[0].bad_setpoints == {}
        # a valid frame after junk in the same datagram still counts
        p0.raw(b"\x00\x01\x02junk" + p0.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(p0.mav))
        msgs = settle(p0, sitl)
        assert any(m.get_type() == "COMMAND_ACK" and m.command == 400 for m in msgs)
        assert not w.armed[0]


def test_signing_required_signed_accepted_unsigned_and_wrong_key_dropped():
    peers = [(0, derive_key(KEY, 1)), 0, (0, bytes(32))]
    with sitl_and_peers(2, peers, secret_key=KEY) as (sitl, good, unsigned, wrong):
        for p in (unsigned, wrong):
            p.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            p.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
        pump(sitl)
        run_for(sitl, 1.1)
        assert not sitl.world.armed[0] and sitl.fleet.setpoints_accepted == 0
        st = sitl.fleet.vehicles[0].codec.stats
        assert st.bad.get("signature") == 4
        assert unsigned.drain() == [] and wrong.drain() == []  # rejected senders are not clients
        assert command(good, sitl, 400, 1) == 0
        assert sitl.world.armed[0]
        run_for(sitl, 1.0)
        msgs = good.drain()
        assert len(msgs) > 20  # telemetry accepted by a verifying receiver: it is signed
        assert good.c.mav.signing.goodsig_count >= len(msgs) and good.c.mav.signing.badsig_count == 0
        # a replayed signed frame (same timestamp) is dropped too
        frame = good.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(good.mav)
        good.raw(frame)
        pump(sitl)
        good.raw(frame)
        pump(sitl)
        assert st.bad.get("signature") == 5 and not sitl.world.armed[0]


def test_signing_key_file_formats(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexf = tmp_path / "hex.key"
    hexf.write_text(KEY.hex() + "\n")
    assert load_signing_key(raw) == KEY == load_signing_key(hexf)
    for bad in (b"short", KEY + b"x", b"zz" * 32):
        f = tmp_path / "bad.key"
        f.write_bytes(bad)
        with pytest.raises(SigningKeyError):
            load_signing_key(f)
    with pytest.raises(SigningKeyError):
        load_signing_key(tmp_path / "missing.key")
    fifo = tmp_path / "fifo.key"
    os.mkfifo(fifo)
    # not regular files: refused at once (a FIFO without a writer would block a plain open, and
    # /dev/zero would be read forever)
    for special in ("/dev/zero", str(fifo), str(tmp_path)):
        with pytest.raises(SigningKeyError, match="regular file"):
            load_signing_key(special)
    big = tmp_path / "big.key"
    big.write_bytes(bytes(10**6))
    with pytest.raises(SigningKeyError, match="1000000 bytes"):
        load_signing_key(big)


def _run_cli(*args, timeout=30):
    p = subprocess.run(sitl_command(*args), capture_output=True, text=True, timeout=timeout,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return p.returncode, p.stdout, p.stderr


def test_user_errors_exit_2_with_one_line(tmp_path):
    base = free_udp_base(8)
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", base + 3))
    try:
        rc, out, err = _run_cli("cube8", "--base-port", str(base))
        assert rc == 2 and err.count("\n") == 1 and f"{base + 3}" in err and "in use" in err and out == ""
    finally:
        blocker.close()
    big = tmp_path / "big.toml"
    big.write_text("[formation]\npositions = %s\nbearing_edges = [[0, 1]]\n" % [[i, 0, -5] for i in range(255)])
    bad_key = tmp_path / "k"
    bad_key.write_bytes(b"123")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    cases = [
        (("no_such_scenario",), "no_such_scenario"),
        ((str(tmp_path / "missing.toml"),), "missing.toml"),
        (("cube8", "--signing-key-file", str(bad_key)), "signing key"),
        (("cube8", "--signing-key-file", str(tmp_path / "nokey")), "nokey"),
        (("cube8", "--signing-key-file", "/dev/zero"), "regular file"),
        (("cube8", "--signing-key-file", str(fifo)), "regular file"),
        (("cube8", "--physics-hz", "1e300"), "--physics-hz"),
        (("cube8", "--max-speed", "inf"), "--max-speed"),
        (("cube8", "--max-speed", "1e300"), "--max-speed"),
        (("cube8", "--speedup", "nan"), "--speedup"),
        (("cube8", "--no-such-flag"), "--no-such-flag"),
        (("cube8", "--speedup", "0"), "--speedup"),
        (("cube8", "--duration", "-1"), "--duration"),
        (("cube8", "--push", "nohostport"), "--push"),
        ((str(big),), "at most 254"),
        (("cube8", "--zenoh-config", str(tmp_path / "nozenoh.json5")), "nozenoh"),
    ]
    for args, needle in cases:
        rc, out, err = _run_cli(*args, "--base-port", str(base))
        assert rc == 2, (args, err)
        assert err.count("\n") == 1 and needle in err and "Traceback" not in err, (args, err)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly_within_a_second(sig):
    base = free_udp_base(8)
    with SitlProcess("cube8", "--base-port", str(base), "--stats") as sp:
        assert sp.ready_line == f"swarm-sitl: ready n=8 ports={base}..{base + 7}"
        peer = Peer(base + 2)
        try:
            peer.mav.heartbeat_send(6, 8, 0, 0, 0)
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end and not peer.of_type("HEARTBEAT"):
                time.sleep(0.05)
            assert peer.of_type("HEARTBEAT")[-1].get_srcSystem() == 3
        finally:
            peer.close()
        t0 = time.monotonic()
        os.killpg(sp.proc.pid, sig)
        rc = sp.proc.wait(5.0)
        elapsed = time.monotonic() - t0
        sp.stop()
        assert rc == 0 and elapsed < 1.0, (rc, elapsed, sp.stderr_text)
        assert '"ticks"' in sp.stderr_text and "Traceback" not in sp.stderr_text
    # its ports are free again
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", base))
    s.close()


def _assert_same_as_pymavlink(got, want):
    """The fast path's messages equal pymavlink's: types, header (system, component, seq) and
    every field (arrays element-wise; NaN equals NaN)."""
    assert [g.get_type() for g in got] == [w.get_type() for w in want]
    for g, w in zip(got, want):
        assert (g.get_srcSystem(), g.get_srcComponent(), g.get_seq()) == (w.get_srcSystem(), w.get_srcComponent(), w.get_seq())
        gd, wd = g.to_dict(), w.to_dict()
        assert gd.keys() == wd.keys()
        for key in gd:
            a, b = np.asarray(gd[key], dtype=object).ravel(), np.asarray(wd[key], dtype=object).ravel()
            assert len(a) == len(b) and all(x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
                                            for x, y in zip(a, b)), key


def _fast_vs_pymavlink(fast, msg, tx, rng, flip: bool):
    """Pack msg with tx (one bit flipped anywhere, header, payload or CRC, if flip), parse it
    with the Codec's fast path and with a fresh pymavlink parser, and check they agree.
    -> (got, want): the fast path's messages and pymavlink's valid ones."""
    from pymavlink.dialects.v20 import common as mavlink

    frame = bytearray(msg.pack(tx))
    tx.seq = (tx.seq + 1) & 0xFF
    if flip:
        frame[rng.integers(0, len(frame))] ^= 1 << int(rng.integers(0, 8))
    ref = mavlink.MAVLink(None, 1, 1)
    ref.robust_parsing = True
    want = [m for m in (ref.parse_buffer(bytes(frame)) or []) if not m.get_type().startswith(("BAD_DATA", "UNKNOWN"))]
    got = fast.parse_datagram(bytes(frame))
    _assert_same_as_pymavlink(got, want)
    return got, want


def test_setpoint_fast_path_decodes_exactly_like_pymavlink():
    """The single-frame #84 receive fast path: same messages, same rejections as pymavlink."""
    from pymavlink.dialects.v20 import common as mavlink  # the dialect the SITL speaks

    from sitl.mav import Codec

    rng = np.random.default_rng(11)
    tx = mavlink.MAVLink(None, 200, 190)
    fast = Codec(1)
    dropped = 0
    for k in range(400):
        f = rng.normal(size=11).astype(np.float32)
        if k % 7 == 0:
            f[rng.integers(0, 11)] = np.nan
        msg = mavlink.MAVLink_set_position_target_local_ned_message(
            int(rng.integers(0, 2**32)), int(rng.integers(0, 256)), int(rng.integers(0, 256)),
            int(rng.integers(0, 256)), int(rng.integers(0, 2**16)), *f.tolist())
        got, want = _fast_vs_pymavlink(fast, msg, tx, rng, flip=k % 3 == 1)
        dropped += not want
    assert 100 < dropped < 200 and fast.stats.messages == 400 - dropped and fast.stats.bad_total >= dropped


def test_attitude_setpoint_fast_path_decodes_exactly_like_pymavlink():
    """#82 (SET_ATTITUDE_TARGET, an array field q[4]) on the single-frame fast path: same
    messages (q a list, as pymavlink gives it), same rejections, truncated zeros restored."""
    from pymavlink.dialects.v20 import common as mavlink

    from sitl.mav import Codec

    rng = np.random.default_rng(12)
    tx = mavlink.MAVLink(None, 200, 190)
    fast = Codec(1)
    slow_calls = []
    slow = fast.mav.parse_buffer
    fast.mav.parse_buffer = lambda data: slow_calls.append(1) or slow(data)  # the generic parser
    dropped = 0
    for k in range(400):
        f = rng.normal(size=8).astype(np.float32)
        if k % 7 == 0:
            f[rng.integers(0, 8)] = np.nan
        if k % 5 == 0:
            f[4:] = 0.0  # trailing zeros (rates + thrust) truncated on the wire
        msg = mavlink.MAVLink_set_attitude_target_message(
            int(rng.integers(0, 2**32)), int(rng.integers(0, 256)), int(rng.integers(0, 256)),
            int(rng.integers(0, 256)), f[:4].tolist(), *f[4:].tolist())
        got, want = _fast_vs_pymavlink(fast, msg, tx, rng, flip=k % 3 == 1)
        for g in got:
            assert g.get_type() == "SET_ATTITUDE_TARGET" and type(g.q) is list and len(g.q) == 4
        dropped += not want
    assert 100 < dropped < 200 and fast.stats.messages == 400 - dropped and fast.stats.bad_total >= dropped
    assert len(slow_calls) <= 134  # only frames with a flipped bit (in the header) leave the fast path


def test_two_setpoint_frames_in_one_datagram_decode_like_pymavlink():
    """An agent's #84 + #82 in ONE datagram (swarm_bridge's send_batch) take the fast path: the
    same two messages as pymavlink gives; with one frame corrupt, pymavlink's result exactly
    (the good frame kept, the bad one counted)."""
    from pymavlink.dialects.v20 import common as mavlink

    from sitl.mav import Codec

    rng = np.random.default_rng(5)
    tx = mavlink.MAVLink(None, 7, 191)
    fast = Codec(1)
    slow_calls = []
    slow = fast.mav.parse_buffer
    fast.mav.parse_buffer = lambda data: slow_calls.append(1) or slow(data)
    corrupt = 0
    for k in range(200):
        v = rng.normal(size=3).astype(np.float32).tolist()
        w = rng.normal(size=3).astype(np.float32).tolist()
        m84 = mavlink.MAVLink_set_position_target_local_ned_message(k, 7, 1, 1, 3527, 0, 0, 0, *v, 0, 0, 0, 0, 0)
        m82 = mavlink.MAVLink_set_attitude_target_message(k, 7, 1, 128, [1.0, 0.0, 0.0, 0.0], *w, 0.5)
        f84 = bytearray(m84.pack(tx))
        tx.seq = (tx.seq + 1) & 0xFF
        f82 = bytearray(m82.pack(tx))
        tx.seq = (tx.seq + 1) & 0xFF
        if k % 4 == 3:  # a flipped payload bit in one of the two frames
            f = f84 if k % 8 == 3 else f82
            f[12] ^= 0x10
            corrupt += 1
        data = bytes(f84 + f82)
        ref = mavlink.MAVLink(None, 1, 1)
        ref.robust_parsing = True
        want = [m for m in (ref.parse_buffer(data) or []) if not m.get_type().startswith(("BAD_DATA", "UNKNOWN"))]
        got = fast.parse_datagram(data)
        _assert_same_as_pymavlink(got, want)
        if k % 4 != 3:
            assert [g.get_type() for g in got] == ["SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"]
    assert len(slow_calls) == corrupt == 50  # only the datagrams with a corrupt frame left the fast path
    assert fast.stats.messages == 2 * 200 - corrupt and fast.stats.bad_total >= corrupt


def test_out_of_range_command_params_get_denied_and_the_vehicle_keeps_serving():
    """A huge finite float where an integer is meant (the message-interval instance), NaN / inf
    where no default exists, enums out of range: COMMAND_ACK DENIED, nothing changes; unknown
    commands UNSUPPORTED; valid commands after them still work."""
    with sitl_and_peers(2, airframe="multirotor") as (sitl, peer):
        s_att = sitl.fleet.telemetry.stream_index[30]
        before = sitl.fleet.telemetry.interval.copy()
        denied = [
            (511, 30, 1e30), (511, 30, math.inf), (511, 30, math.nan), (511, 30, -2.0), (511, 1e30, 1000.0),
            (511, math.nan, 1000.0), (512, 1e30), (512, -1.0), (512, math.inf), (400, 2), (400, -1), (400, math.nan),
            (400, 1e30), (176, 1, 1e10, 0), (176, 1, 6, math.inf), (176, math.nan, 6), (176, 256, 6), (22, 0, 0, 0, 0, 0, 0, 1e30),
            (22, 0, 0, 0, 0, 0, 0, -math.inf),
            (511, 0, -1), (511, 0, 5e6),  # HEARTBEAT off or below 1 Hz: the peers would declare the vehicle lost
        ]
        for cmd, *params in denied:
            assert command(peer, sitl, cmd, *params) == 2, (cmd, params)  # MAV_RESULT_DENIED
        assert command(peer, sitl, 31000, 1e30) == 3  # unknown command: UNSUPPORTED
        assert command(peer, sitl, 511, 99999, 1000.0) == 3  # a stream this stub does not have
        np.testing.assert_array_equal(sitl.fleet.telemetry.interval, before)
        assert not sitl.world.armed[0] and sitl.fleet.vehicles[0].mode == "AUTO.LOITER"
        assert sitl.fleet.vehicles[0].handler_errors == 0
        # the same commands in range are accepted
        assert command(peer, sitl, 511, 30, 1e5) == 0
        assert sitl.fleet.telemetry.interval[s_att, 0] == round(0.1 / DT)
        assert command(peer, sitl, 511, 30, 3.6e9) == 0  # an hour between messages: the upper bound
        assert command(peer, sitl, 511, 30, -1) == 0 and sitl.fleet.telemetry.interval[s_att, 0] == 0
        assert command(peer, sitl, 400, 1) == 0 and sitl.world.armed[0]
        assert command(peer, sitl, 22, 0, 0, 0, 0, 0, 0, math.nan) == 0  # NaN altitude: MIS_TAKEOFF_ALT


def test_telemetry_of_a_vehicle_far_away_still_packs():
    """GLOBAL_POSITION_INT's int32 fields saturate instead of overflowing the packer."""
    with sitl_and_peers(2) as (sitl, peer):
        peer.mav.heartbeat_send(6, 8, 0, 0, 0)
        pump(sitl)
        sitl.world.p_ned[0] = (9e7, -4e7, -3e9)  # far beyond any local frame, 3e6 km up
        for _ in range(int(0.5 / DT)):
            sitl.step()
        g = peer.of_type("GLOBAL_POSITION_INT")[-1]
        assert -900_000_000 <= g.lat <= 900_000_000 and -1_800_000_000 <= g.lon <= 1_800_000_000
        assert g.relative_alt == g.alt == 2**31 - 1  # 3e9 m up: saturated
