"""decode_batch gives exactly what schema.decode gives, payload by payload: the same messages
(every field equal, NaN where NaN) and the same rejections (error text and reason), on seeded
random valid payloads of every type and on corrupted copies of them."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest

from swarm_bridge.bus import schema as S
from swarm_bridge.bus.batch_decode import MIN_BATCH, decode_batch
from swarm_bridge.bus.codes import _STATE_FLAGS_ALL
from swarm_bridge.bus.subscriber import BusSubscriber

N = 12


def _unit(rng, k):
    b = rng.normal(size=(k, 3))
    return b / np.linalg.norm(b, axis=1)[:, None]


def _quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _valid(rng) -> bytes:
    kind = rng.integers(0, 6)
    a = int(rng.integers(0, N))
    k = int(rng.integers(0, 6))
    ids = rng.choice([j for j in range(N) if j != a], size=k, replace=False)
    t = float(rng.uniform(0, 100))
    if kind == 0:
        return S.Camera(a, int(rng.integers(0, 2**40)), t, t + 1e9, ids, _unit(rng, k), rng.uniform(0, 0.1, k),
                        _quat(rng) if rng.random() < 0.7 else None).encode()
    if kind == 1:
        return S.Range(a, int(rng.integers(0, 2**40)), t, t + 1e9, ids, rng.uniform(0.1, 50, k), rng.uniform(0, 1, k)).encode()
    if kind == 2:
        flags = rng.integers(1, 4, k)
        dstar = np.where(flags & S.EDGE_DISTANCE, rng.uniform(1, 5, k), np.where(rng.random(k) < 0.5, np.nan, 2.0))
        r = np.where(rng.random(k) < 0.2, np.nan, rng.uniform(0.5, 9, k))
        return S.Share(a, int(rng.integers(0, 2**40)), t, t - 0.01, _quat(rng), ids, flags, _unit(rng, k), r,
                       _unit(rng, k), dstar).encode()
    if kind == 3:
        nan = rng.random() < 0.3
        return S.State(agent=a, seq=int(rng.integers(0, 2**40)), t_sim=t, t_wall=t + 1e9,
                       t_meas=np.nan if nan else t, p_ned=rng.normal(size=3),
                       q_ned_body=np.full(4, np.nan) if nan else _quat(rng), v_body_cmd=rng.normal(size=3),
                       sp_yaw_rate=float(rng.normal()), loop_latency=0.002, setpoints_sent=int(rng.integers(0, 9999)),
                       flags=S.STATE_OFFBOARD | S.STATE_ARMED, control_mode=int(rng.integers(0, 3)),
                       flight_mode=["OFFBOARD", "", "GUIDED", "hold é"][int(rng.integers(0, 4))]).encode()
    if kind == 4:
        return S.Clock(t, 1.0, int(rng.integers(0, 999)), t + 1e9).encode()
    return S.Event(S.SOURCE_SITL, t, S.Level.INFO, S.EventCode.STARTED, "x", t).encode()


def _corrupt(rng, p: bytes) -> bytes:
    b = bytearray(p)
    how = rng.integers(0, 9)
    if how == 0 and len(b) > 8:  # a random byte anywhere
        b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
    elif how == 1 and len(b) > 8:  # a random f64 slot after the header: NaN, inf, -1, 2, 1 + 2e-6
        off = int(rng.integers(8, max(9, len(b) - 8)))
        struct.pack_into("<d", b, off, [np.nan, np.inf, -np.inf, -1.0, 2.0, 1.0 + 2e-6, 0.0][int(rng.integers(0, 7))])
    elif how == 2:  # truncated / extended
        b = b[:int(rng.integers(0, len(b)))] if rng.random() < 0.5 else b + bytes(int(rng.integers(1, 40)))
    elif how == 3 and len(b) > 12:  # count field
        struct.pack_into("<H", b, 10, int(rng.integers(0, 8)))
    elif how == 4 and len(b) >= 8:  # body_len off
        struct.pack_into("<I", b, 4, max(0, len(b) - 8 + int(rng.integers(-3, 4))))
    elif how == 5 and len(b) >= 4:  # another type
        b[3] = int(rng.integers(0, 12))
    elif how == 6 and len(b) > 12:  # agent id
        struct.pack_into("<H", b, 8, int(rng.integers(0, N + 3)))
    elif how == 7 and len(b) > 40:  # a u16 near the end (ids, flags)
        off = len(b) - 2 * int(rng.integers(1, 6))
        struct.pack_into("<H", b, max(8, off), int(rng.integers(0, N + 2)))
    elif how == 8 and len(b) > 2:
        b[int(rng.integers(0, 3))] ^= 0xFF  # magic / version
    return bytes(b)


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not (x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)):
                return False
        elif isinstance(x, float) and isinstance(y, float):
            if not (x == y or (x != x and y != y)):
                return False
        elif x != y:
            return False
    return True


def _reference(payloads, n):
    out = []
    for p in payloads:
        try:
            out.append(S.decode(p, n))
        except S.SchemaError as e:
            out.append(e)
    return out


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("n", [N, None])
def test_batch_equals_decode_on_valid_and_corrupted(seed, n, monkeypatch):
    import swarm_bridge.bus.batch_decode as bd

    fallbacks = []
    monkeypatch.setattr(bd, "decode", lambda p, n=None: (fallbacks.append(p), S.decode(p, n))[1])
    rng = np.random.default_rng(seed)
    payloads = []
    for _ in range(400):
        p = _valid(rng)
        payloads.append(_corrupt(rng, p) if rng.random() < 0.5 else p)
    got, want = decode_batch(payloads, n), _reference(payloads, n)
    accepted = 0
    for p, g, w in zip(payloads, got, want):
        if isinstance(w, S.SchemaError):
            assert isinstance(g, S.SchemaError), (p, g, w)
            assert (str(g), g.reason) == (str(w), w.reason)
        else:
            assert _same(g, w), (p, g, w)
            accepted += 1
    assert 100 < accepted < 380  # both sides exercised
    # every accepted Camera / Range / Share / State came from the batch checks, not the fallback
    fast = sum(not isinstance(w, S.SchemaError) and not isinstance(w, (S.Clock, S.Event)) for w in want)
    assert len(fallbacks) == len(payloads) - fast


def test_batch_catches_each_entry_check(monkeypatch):
    """One payload per check, each with a single bad entry among good ones (duplicates, own id,
    id >= n, a non-unit bearing, a negative std, a bad Share flag, a distance edge without d*)."""
    import swarm_bridge.bus.batch_decode as bd

    fallbacks = []
    monkeypatch.setattr(bd, "decode", lambda p, n=None: (fallbacks.append(p), S.decode(p, n))[1])
    rng = np.random.default_rng(7)
    good = [_valid(rng) for _ in range(12 * MIN_BATCH)]  # >= MIN_BATCH of each type
    b = _unit(rng, 3)
    q = _quat(rng)
    bad = [
        S.Camera(1, 0, 1.0, 2.0, np.array([2, 3, 2]), b, np.full(3, 0.01)).encode(),
        S.Camera(1, 0, 1.0, 2.0, np.array([2, 1, 4]), b, np.full(3, 0.01)).encode(),
        S.Camera(1, 0, 1.0, 2.0, np.array([2, 3, N]), b, np.full(3, 0.01)).encode(),
        S.Camera(1, 0, 1.0, 2.0, np.array([2, 3, 4]), b * np.array([[1.0], [1.0 + 2e-6], [1.0]]), np.full(3, 0.01)).encode(),
        S.Camera(1, 0, 1.0, 2.0, np.array([2, 3, 4]), b, np.array([0.01, -1e-9, 0.0])).encode(),
        S.Camera(1, 0, 1.0, 2.0, np.array([2, 3, 4]), b, np.full(3, 0.01), q * 1.00001).encode(),
        S.Range(1, 0, 1.0, 2.0, np.array([2, 3, 4]), np.array([1.0, 0.0, 2.0]), np.full(3, 0.05)).encode(),
        S.Share(1, 0, 1.0, 1.0, q, np.array([2, 3, 4]), np.array([1, 4, 1]), b, np.ones(3), b, np.ones(3)).encode(),
        S.Share(1, 0, 1.0, 1.0, q, np.array([2, 3, 4]), np.array([1, 2, 1]), b, np.ones(3), b,
                np.array([1.0, np.nan, 1.0])).encode(),
        S.Share(1, 0, 1.0, 1.0, q, np.array([2, 3, 4]), np.array([1, 1, 1]), b, np.array([1.0, np.inf, 1.0]), b,
                np.ones(3)).encode(),
        S.State(agent=1, q_ned_body=np.array([1.0, np.nan, 0.0, 0.0])).encode(),
        S.State(agent=1, flags=next(1 << i for i in range(32) if not (1 << i) & _STATE_FLAGS_ALL)).encode(),
        S.State(agent=1, control_mode=3).encode(),
    ]
    payloads = good + bad
    got, want = decode_batch(payloads, N), _reference(payloads, N)
    for g, w in zip(got[len(good):], want[len(good):]):
        assert isinstance(w, S.SchemaError) and isinstance(g, S.SchemaError) and str(g) == str(w)
    assert all(_same(g, w) for g, w in zip(got[:len(good)], want[:len(good)]))
    # the batch checks flagged exactly the bad ones (and the types without a batch path)
    others = sum(isinstance(w, (S.Clock, S.Event)) for w in want)
    assert len(fallbacks) == len(bad) + others


def test_subscriber_batch_mode_counts_as_per_message(tmp_path):
    """A pull subscriber with batch=True returns the same messages and counts the same
    rejections (by reason) as one without, over a real zenoh session on loopback."""
    import time

    from swarm_bridge.bus.session import free_tcp_endpoint, open_session

    rng = np.random.default_rng(3)
    payloads = [_valid(rng) for _ in range(300)]
    payloads = [(_corrupt(rng, p) if rng.random() < 0.3 else p) for p in payloads]
    ep = free_tcp_endpoint()
    router = open_session("router", listen=[ep])
    try:
        client = open_session("client", connect=[ep])
        try:
            subs = [BusSubscriber(router, "bt/**", n=N, pull=True, expect=(S.Camera, S.Share, S.State, S.Range),
                                  batch=batch) for batch in (False, True)]
            time.sleep(0.3)
            pub = client.declare_publisher("bt/x")
            for p in payloads:
                pub.put(p)
            deadline = time.monotonic() + 10
            got = [[], []]
            while time.monotonic() < deadline and sum(s.received + s.rejected for s in subs) < 2 * len(payloads):
                for j, s in enumerate(subs):
                    got[j].extend(s.poll())
                time.sleep(0.05)
            for j, s in enumerate(subs):
                got[j].extend(s.poll())
            assert subs[0].received + subs[0].rejected == len(payloads)
            assert (subs[1].received, subs[1].rejected, dict(subs[1].rejected_by)) == \
                (subs[0].received, subs[0].rejected, dict(subs[0].rejected_by))
            assert len(got[0]) == len(got[1]) and all(_same(a, b) and ka == kb for (a, ka), (b, kb) in zip(*got))
            for s in subs:
                s.close()
        finally:
            client.close()
    finally:
        router.close()
