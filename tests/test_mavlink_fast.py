"""mavlink_fast: the control loop's frames are pymavlink's bytes, and its reader agrees with
pymavlink's parser on every frame it takes (seeded random fields, truncated payloads, bad CRCs)."""

from __future__ import annotations

import numpy as np

from swarm_bridge.mavlink_fast import FAST_RX, frame_of, split_frames
from swarm_bridge.mavlink_link import _WANTED, mavlink


def _mav(sysid=7, compid=191, seq=0):
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    return m


def _setpoints(rng):
    """#84 and #82 with random fields; every third one with zero tails (MAVLink 2 strips them)."""
    out = []
    for k in range(60):
        f = rng.normal(size=16) * 10.0
        if k % 3 == 0:
            f[9:] = 0.0
        t = int(rng.integers(0, 2**32))
        tail = (0, 0, 0) if k % 3 == 0 else (int(rng.integers(0, 256)), int(rng.integers(0, 256)), 1)
        out.append(mavlink.MAVLink_set_position_target_local_ned_message(
            t, tail[0], tail[1], tail[2], int(rng.integers(0, 2**16)) if k % 3 else 0, *f[:11]))
        q = list(rng.normal(size=4))
        out.append(mavlink.MAVLink_set_attitude_target_message(
            t, tail[0], tail[1], 0 if k % 3 == 0 else int(rng.integers(0, 256)), q, *f[11:14], 0.0 if k % 3 == 0 else f[14]))
    return out


def test_sent_frames_are_pymavlinks_bytes():
    rng = np.random.default_rng(4)
    for k, msg in enumerate(_setpoints(rng)):
        seq, sysid = (250 + k) % 256, 1 + k % 254
        want = msg.pack(_mav(sysid, 191, seq))
        assert frame_of(msg, seq, sysid, 191) == want, (k, msg)
    assert frame_of(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), 0, 1, 1) is None  # not ours: pymavlink


def _telemetry(rng, n=40):
    src = _mav(3, 1)
    frames, msgs = [], []
    for k in range(n):
        t = int(rng.integers(0, 2**32))
        if k % 2:
            m = mavlink.MAVLink_attitude_quaternion_message(t, *rng.normal(size=7), [0.0] * 4 if k % 4 == 1 else list(rng.normal(size=4)))
        else:
            v = rng.normal(size=6)
            if k % 4 == 0:
                v[3:] = 0.0  # zero velocity: a truncated payload
            m = mavlink.MAVLink_local_position_ned_message(t, *v)
        frames.append(m.pack(src))
        src.seq = (src.seq + 1) % 256
        msgs.append(m)
    return frames, msgs


def test_read_frames_match_pymavlinks_parser():
    rng = np.random.default_rng(5)
    frames, msgs = _telemetry(rng)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(_mav(3, 1))  # wanted, not fast
    gpi = mavlink.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(_mav(3, 1))  # not wanted
    data = b"".join(frames[:20]) + hb + gpi + b"".join(frames[20:])
    fast, rest, bad = split_frames(data, _WANTED)
    assert bad == 0 and rest == hb
    assert len(fast) == len(msgs)
    parser = mavlink.MAVLink(None)
    for (msg_id, sysid, compid, fields), m in zip(fast, msgs):
        ref = parser.decode(bytearray(m.get_msgbuf()))
        assert (msg_id, sysid, compid) == (ref.get_msgId(), 3, 1)
        names = ref.ordered_fieldnames
        got = dict(zip(names, fields if msg_id == 32 else fields[:8] + (list(fields[8:]),)))
        for name in names:
            want = getattr(ref, name)
            assert np.allclose(got[name], want, rtol=0, atol=0), (name, got[name], want)
    assert set(FAST_RX) == {31, 32}


def test_bad_crc_signed_and_mavlink1_frames_are_not_taken():
    rng = np.random.default_rng(6)
    frames, _ = _telemetry(rng, 4)
    broken = bytearray(frames[1])
    broken[12] ^= 0x40  # a payload bit: the CRC no longer matches
    signer = _mav(3, 1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signed = mavlink.MAVLink_attitude_quaternion_message(1, 1.0, 0, 0, 0, 0, 0, 0, [0.0] * 4).pack(signer)
    v1 = mavlink.MAVLink_attitude_quaternion_message(1, 1.0, 0, 0, 0, 0, 0, 0, [0.0] * 4).pack(_mav(3, 1), force_mavlink1=True)
    fast, rest, bad = split_frames(frames[0] + bytes(broken) + signed + v1 + frames[2], _WANTED)
    assert bad == 1
    assert [f[0] for f in fast] == [32, 32]  # frames 0 and 2 (even k: LOCAL_POSITION_NED)
    assert rest == signed + v1  # pymavlink checks the signature and reads MAVLink 1
    # a datagram cut inside a fast frame: the tail goes to pymavlink, which reports BAD_DATA
    fast, rest, bad = split_frames(frames[0] + frames[1][:-3], _WANTED)
    assert len(fast) == 1 and rest == frames[1][:-3] and bad == 0


def test_junk_is_left_to_pymavlink():
    frames, _ = _telemetry(np.random.default_rng(7), 2)
    junk = b"\x00\x01garbage"  # no magic: everything from here on goes to the parser (BAD_DATA)
    fast, rest, bad = split_frames(frames[0] + junk + frames[1], _WANTED)
    assert len(fast) == 1 and rest == junk + frames[1]
    # a stray magic byte starts a bogus "frame" over the next one: nothing bogus is taken (CRC)
    fast, rest, bad = split_frames(frames[0] + b"\xfd\x05" + frames[1], _WANTED)
    assert [f[3] for f in fast] == [split_frames(frames[0], _WANTED)[0][0][3]]


def test_frames_packed_at_once_are_pymavlinks_bytes():
    """pack_frames (the SITL's telemetry of all vehicles at one rate) and Codec.encode_fast_many
    give pymavlink's frames: random fields, zero tails (truncated), all-zero payloads, seq wrap;
    signed codecs fall back to one signed frame each."""
    from sitl.mav import FAST, Codec
    from swarm_bridge.mavlink_fast import pack_frames, payload_dtype

    rng = np.random.default_rng(11)
    for msg_id, cls in ((30, mavlink.MAVLink_attitude_message), (31, mavlink.MAVLink_attitude_quaternion_message),
                        (32, mavlink.MAVLink_local_position_ned_message), (33, mavlink.MAVLink_global_position_int_message)):
        dt = payload_dtype(cls.unpacker)
        assert dt == FAST[msg_id].dtype and dt.itemsize == cls.unpacker.size
        m = 50
        rec = np.zeros(m, dt)
        for j, name in enumerate(dt.names):
            kind = dt[name].kind
            if kind == "f":
                rec[name] = rng.normal(size=m) * 10.0
            else:
                info = np.iinfo(dt[name])
                rec[name] = rng.integers(max(info.min, -2**31), min(info.max, 2**31 - 1), m)
            rec[name][rng.random(m) < 0.3] = 0  # zero tails on some rows
        rec[3] = np.zeros((), dt)  # an all-zero payload keeps its first byte
        seqs = [(250 + k) % 256 for k in range(m)]
        sysids = [1 + k for k in range(m)]
        got = pack_frames(msg_id, rec, seqs, sysids, 1)
        for k, row in enumerate(rec.tolist()):
            msg = cls(*cls.unpacker.unpack(cls.unpacker.pack(*row))[:len(cls.fieldnames)]) if msg_id != 31 else cls(
                *row[:8], list(row[8:12]))
            assert got[k] == msg.pack(_mav(sysids[k], 1, seqs[k])), (msg_id, k)
        codecs = [Codec(1 + k, 1) for k in range(m)]
        for c, s in zip(codecs, seqs):
            c.mav.seq = s
        ref = [Codec(1 + k, 1) for k in range(m)]
        for c, s in zip(ref, seqs):
            c.mav.seq = s
        assert Codec.encode_fast_many(FAST[msg_id], rec, codecs) == [
            c.encode_fast(FAST[msg_id], *row) for c, row in zip(ref, rec.tolist())]
        assert [c.mav.seq for c in codecs] == [c.mav.seq for c in ref]
    key = bytes(range(32))
    signed = [Codec(5, 1, key), Codec(6, 1, key)]
    ref = [Codec(5, 1, key), Codec(6, 1, key)]
    for a, b in zip(signed, ref):
        b.mav.signing.timestamp = a.mav.signing.timestamp
    rec = np.zeros(2, FAST[32].dtype)
    rec["v1"] = 1.5
    assert Codec.encode_fast_many(FAST[32], rec, signed) == [c.encode_fast(FAST[32], *row) for c, row in zip(ref, rec.tolist())]
