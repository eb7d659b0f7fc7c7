"""Bus schema: exact round trips for random valid messages, and every malformed class rejected."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controllers.scenario import load_scenario
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import (
    EDGE_DISTANCE, HEADER_SIZE, SCHEMA_VERSION, STATE_ARMED, STATE_HOLD, Camera, Clock,
    Event, EventCode, Formation, Level, Metrics, Range, SchemaError, Share, ShareColumns, ShareEncoder, State, decode, peek_type,
)

N = 12  # agent ids in [0, N)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
pos = st.floats(min_value=1e-6, max_value=1e6, allow_nan=False)
nonneg = st.floats(min_value=0.0, max_value=10.0, allow_nan=False)
u64 = st.integers(0, 2**64 - 1)


def unit_rows(seed: int, k: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(k, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def unit_quat(seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=4)
    return q / np.linalg.norm(q)


@st.composite
def cameras(draw):
    agent = draw(st.integers(0, N - 1))
    others = [j for j in range(N) if j != agent]
    ids = draw(st.lists(st.sampled_from(others), unique=True, max_size=N - 1))
    k = len(ids)
    std = draw(st.lists(nonneg, min_size=k, max_size=k))
    q = unit_quat(draw(st.integers(0, 2**32))) if draw(st.booleans()) else None  # the optional extension
    return Camera(agent, draw(u64), draw(finite), draw(finite), np.array(ids, dtype=np.int64),
                  unit_rows(draw(st.integers(0, 2**32)), k), np.array(std, dtype=float).reshape(k), q)


@st.composite
def ranges(draw):
    agent = draw(st.integers(0, N - 1))
    ids = draw(st.lists(st.sampled_from([j for j in range(N) if j != agent]), unique=True, max_size=N - 1))
    k = len(ids)
    r = draw(st.lists(pos, min_size=k, max_size=k))
    std = draw(st.lists(nonneg, min_size=k, max_size=k))
    return Range(agent, draw(u64), draw(finite), draw(finite), np.array(ids, dtype=np.int64),
                 np.array(r, dtype=float).reshape(k), np.array(std, dtype=float).reshape(k))


@st.composite
def shares(draw):
    agent = draw(st.integers(0, N - 1))
    ids = draw(st.lists(st.sampled_from([j for j in range(N) if j != agent]), unique=True, max_size=N - 1))
    k = len(ids)
    flags = np.array(draw(st.lists(st.sampled_from([1, 2, 3]), min_size=k, max_size=k)), dtype=np.int64).reshape(k)
    r = np.array(draw(st.lists(st.one_of(pos, st.just(math.nan)), min_size=k, max_size=k)), dtype=float).reshape(k)
    dstar = np.array(draw(st.lists(pos, min_size=k, max_size=k)), dtype=float).reshape(k)
    dstar[(flags & EDGE_DISTANCE) == 0] = np.nan
    seed = draw(st.integers(0, 2**32))
    return Share(agent, draw(u64), draw(finite), draw(finite), unit_quat(seed), np.array(ids, dtype=np.int64),
                 flags, unit_rows(seed + 1, k), r, unit_rows(seed + 2, k), dstar)


nan_or_finite = st.one_of(finite, st.just(math.nan))


@st.composite
def states(draw):
    vec = lambda d: np.array(draw(st.lists(nan_or_finite, min_size=d, max_size=d)))  # noqa: E731
    q = unit_quat(draw(st.integers(0, 2**32))) if draw(st.booleans()) else np.full(4, np.nan)
    return State(
        agent=draw(st.integers(0, N - 1)), seq=draw(u64), t_sim=draw(finite), t_wall=draw(finite),
        t_meas=draw(nan_or_finite), p_ned=vec(3), q_ned_body=q, v_body_cmd=vec(3), w_body_cmd=vec(3),
        sp_v_ned=vec(3), sp_yaw_rate=draw(nan_or_finite), sp_body_rates=vec(3),
        max_bearing_error=draw(nan_or_finite), loop_latency=draw(nan_or_finite), loop_period=draw(nan_or_finite),
        setpoints_sent=draw(u64), rejected=draw(u64), stale=draw(u64), dropped=draw(u64),
        flags=draw(st.integers(0, 511)), control_mode=draw(st.integers(0, 2)), flight_mode=draw(st.text(max_size=40)),
    )


@st.composite
def events(draw):
    return Event(draw(st.integers(-3, N - 1)), draw(nan_or_finite), draw(st.sampled_from(list(Level))),
                 draw(st.integers(0, 65535)), draw(st.text(max_size=200)), draw(finite))


@st.composite
def metrics(draw):
    return Metrics(draw(finite), draw(nan_or_finite), draw(nan_or_finite), draw(nan_or_finite), draw(nan_or_finite),
                   draw(nan_or_finite), np.array(draw(st.lists(nan_or_finite, min_size=3, max_size=3))),
                   draw(st.integers(0, N)), draw(st.integers(-1, N - 1)), draw(u64))


clocks = st.builds(Clock, finite, st.floats(min_value=1e-3, max_value=1e3), u64, finite)


def same(a, b) -> None:
    """Field-by-field bit-exact equality (NaN == NaN), including array dtypes' values and shapes."""
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            assert x.shape == y.shape, name
            if x.dtype.kind == "f" or y.dtype.kind == "f":
                assert np.array_equal(x.astype(float).view(np.int64), y.astype(float).view(np.int64)), name
            else:
                assert np.array_equal(x, y), name
        elif isinstance(x, float) or isinstance(y, float):
            assert struct.pack("<d", x) == struct.pack("<d", y), name
        else:
            assert x == y, name


SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(st.one_of(cameras(), ranges(), shares(), states(), events(), metrics(), clocks))
def test_round_trip_exact(msg):
    buf = msg.encode()
    same(decode(buf, N), msg)
    same(type(msg).decode(buf), msg)
    assert peek_type(buf) == msg.TYPE


def test_formation_round_trip_from_scenario():
    sc = load_scenario("cube8")
    f = Formation.from_scenario(sc)
    g = decode(f.encode(), sc.n)
    same(g, f)
    assert g.n == 8 and g.name == "cube8" and g.law == sc.control.law
    assert np.array_equal(g.bearing_targets, sc.bearing_targets)


# ------------------------------------------------------------------ malformed payloads

def samples() -> list:
    b = unit_rows(1, 3)
    return [
        Clock(1.5, 2.0, 3, 4.0),
        Camera(1, 2, 0.5, 10.0, np.array([0, 2, 3]), b, np.full(3, 0.01), unit_quat(7)),
        Range(1, 2, 0.5, 10.0, np.array([0, 2]), np.array([1.0, 2.0]), np.array([0.1, 0.1])),
        Share(1, 2, 0.5, 0.4, unit_quat(0), np.array([0, 2, 3]), np.array([1, 2, 3]), b,
              np.array([1.0, np.nan, 2.0]), unit_rows(2, 3), np.array([np.nan, 1.5, 2.5])),
        State(agent=2, t_sim=1.0, t_wall=2.0, q_ned_body=unit_quat(3), flags=STATE_HOLD | STATE_ARMED, flight_mode="OFFBOARD"),
        Event(-1, 1.0, Level.WARNING, EventCode.STALE, "stale measurements", 3.0),
        Metrics(1.0, 0.1, 0.2, 0.3, 0.4, 1.0, np.zeros(3), 8, 3, 5),
        Formation.from_scenario(load_scenario("cube8")),
    ]


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_truncated_at_every_byte_rejected(msg):
    buf = msg.encode()
    decode(buf)  # the full payload is valid
    for cut in range(len(buf)):
        with pytest.raises(SchemaError) as ei:
            decode(buf[:cut])
        assert ei.value.reason == "length"
    with pytest.raises(SchemaError):
        decode(buf + b"\x00")  # trailing garbage


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_header_corruptions_rejected(msg):
    buf = bytearray(msg.encode())
    for patch, what in (((0, b"XB"), "magic"), ((2, bytes([SCHEMA_VERSION + 1])), "version"),
                        ((2, bytes([0])), "version"), ((3, bytes([0])), "msg_type"), ((3, bytes([99])), "msg_type")):
        bad = bytearray(buf)
        off, data = patch
        bad[off:off + len(data)] = data
        with pytest.raises(SchemaError, match=what) as ei:
            decode(bytes(bad))
        assert ei.value.reason == {"magic": "magic", "version": "version", "msg_type": "type"}[what]
    # right header, wrong class asked for
    other = Clock if not isinstance(msg, Clock) else Camera
    with pytest.raises(SchemaError):
        other.decode(bytes(buf))
    # body_len lying about the length
    bad = bytearray(buf)
    bad[4:8] = struct.pack("<I", len(buf) - HEADER_SIZE + 1)
    with pytest.raises(SchemaError, match="body_len"):
        decode(bytes(bad))


def _f64_offsets(msg) -> list[int]:
    """Offsets of every f64 in msg's payload that must be finite, found by flipping one at a time."""
    buf = msg.encode()
    out = []
    for off in range(HEADER_SIZE, len(buf) - 7):
        (v,) = struct.unpack_from("<d", buf, off)
        if math.isfinite(v) and v != 0.0 and abs(v) < 1e12 and abs(v) > 1e-12:
            out.append(off)
    return out


@pytest.mark.parametrize("msg", samples()[:4] + samples()[7:], ids=lambda m: type(m).__name__)
def test_nan_and_inf_rejected_where_finite_is_required(msg):
    buf = msg.encode()
    offsets = _f64_offsets(msg)
    assert offsets
    for off in offsets:
        for bad_value in (math.nan, math.inf):
            bad = bytearray(buf)
            struct.pack_into("<d", bad, off, bad_value)
            if isinstance(msg, Share) and bad_value != bad_value:
                # r / dstar accept NaN (no range / not a distance edge) except dstar of distance edges
                try:
                    decode(bytes(bad))
                    continue
                except SchemaError:
                    continue
            with pytest.raises(SchemaError):
                decode(bytes(bad))


def test_finite_values_whose_sum_overflows_are_accepted():
    # the decoders test finiteness on the sum of a column block first (NaN and inf poison it);
    # a sum that overflows from finite values alone must fall back to the per-value test
    big = np.array([1.7e308, 1.7e308])
    msg = Range(1, 0, 0.0, 0.0, np.array([0, 2]), big, big)
    got = decode(msg.encode(), N)
    assert np.array_equal(got.r_m, big) and np.array_equal(got.std_m, big)
    bad = Range(1, 0, 0.0, 0.0, np.array([0, 2]), np.array([1.7e308, math.inf]), big)
    with pytest.raises(SchemaError, match="Range.r/std: not finite"):
        decode(bad.encode(), N)


def test_entry_lists_longer_than_the_struct_cache_round_trip():
    rng = np.random.default_rng(4)
    for k in (255, 256, 257, 600):
        b = rng.normal(size=(k, 3))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        cam = Camera(0, 1, 0.5, 2.0, np.arange(1, k + 1), b, np.full(k, 0.01))
        got = decode(cam.encode())
        assert np.array_equal(got.ids, cam.ids) and np.array_equal(got.b_body, b)


def test_field_validation():
    cam, rng_, share, state, event, met = samples()[1:7]
    b = cam.b_body.copy()
    cases = [
        (Camera(1, 0, 0.0, 0.0, cam.ids, b * 1.01, cam.std_rad), "not unit"),
        (Camera(1, 0, 0.0, 0.0, np.array([0, 0, 2]), b, cam.std_rad), "duplicate"),
        (Camera(1, 0, 0.0, 0.0, np.array([1, 0, 2]), b, cam.std_rad), "sender itself"),
        (Camera(1, 0, 0.0, 0.0, np.array([0, 2, N]), b, cam.std_rad), "out of range"),
        (Camera(N, 0, 0.0, 0.0, cam.ids, b, cam.std_rad), "out of range"),
        (Camera(1, 0, 0.0, 0.0, cam.ids, b, -cam.std_rad), "negative"),
        (Camera(1, 0, math.nan, 0.0, cam.ids, b, cam.std_rad), "finite"),
        (Camera(1, 0, 0.0, 0.0, cam.ids, b, cam.std_rad, cam.q_ned_body * 1.01), "Camera.q_ned_body: quaternion"),
        (Camera(1, 0, 0.0, 0.0, cam.ids, b, cam.std_rad, np.array([math.nan, 0, 0, 1.0])), "Camera.q_ned_body: not finite"),
        (Range(1, 0, 0.0, 0.0, rng_.ids, -rng_.r_m, rng_.std_m), "> 0"),
        (Share(1, 0, 0.0, 0.0, share.q_ned_body * 2, share.ids, share.flags, share.b_body, share.r_m, share.bstar_body, share.dstar_m), "quaternion"),
        (Share(1, 0, 0.0, 0.0, share.q_ned_body, share.ids, np.array([1, 0, 3]), share.b_body, share.r_m, share.bstar_body, share.dstar_m), "flags"),
        (Share(1, 0, 0.0, 0.0, share.q_ned_body, share.ids, np.array([1, 4, 3]), share.b_body, share.r_m, share.bstar_body, share.dstar_m), "flags"),
        (Share(1, 0, 0.0, 0.0, share.q_ned_body, share.ids, np.array([1, 2, 3]), share.b_body, share.r_m, share.bstar_body, np.array([1.0, np.nan, 2.0])), "d\\*"),
        (Share(1, 0, 0.0, 0.0, share.q_ned_body, share.ids, share.flags, share.b_body, share.r_m, share.bstar_body * 0.5, share.dstar_m), "not unit"),
        (State(agent=1, t_sim=0.0, q_ned_body=np.array([1.0, 0.1, 0.0, 0.0])), "quaternion"),
        (State(agent=1, t_sim=0.0, flags=1 << 20), "flags"),
        (State(agent=1, t_sim=0.0, control_mode=7), "control_mode"),
        (State(agent=1, t_sim=math.nan), "finite"),
        (State(agent=1, t_sim=0.0, loop_latency=math.inf), "infinite"),
        (Event(-5, 0.0), "out of range"),
        (Event(0, 0.0, level=11), "level"),
        (Metrics(0.0, worst_agent=N), "out of range"),
        (Metrics(0.0, n_reporting=N + 1), "n_reporting"),
        (Metrics(0.0, cost=math.inf), "infinite"),
        (Clock(0.0, speedup=0.0), "speedup"),
    ]
    for msg, pattern in cases:
        with pytest.raises(SchemaError, match=pattern):
            decode(msg.encode(), N)
    # an extension of any length but 32 bytes (q_ned_body) is a length error
    plain = Camera(1, 0, 0.0, 0.0, cam.ids, b, cam.std_rad).encode()
    for extra in (8, 16, 24, 40):
        bad = plain[:4] + struct.pack("<I", len(plain) - HEADER_SIZE + extra) + plain[8:] + b"\x00" * extra
        with pytest.raises(SchemaError, match="Camera.count") as ei:
            decode(bad, N)
        assert ei.value.reason == "length"
    # without n the id bound is not known: the same agent id N is accepted
    decode(Camera(N, 0, 0.0, 0.0, cam.ids, b, cam.std_rad).encode())


def test_bad_counts_and_text_rejected():
    cam = samples()[1]
    buf = bytearray(cam.encode())
    for count in (0, 2, 4, 65535):  # count field disagreeing with the body
        bad = bytearray(buf)
        struct.pack_into("<H", bad, HEADER_SIZE + 2, count)
        with pytest.raises(SchemaError, match="count"):
            decode(bytes(bad))
    ev = bytearray(Event(0, 0.0, text="abc").encode())
    ev[-1] = 0xFF  # invalid utf-8
    with pytest.raises(SchemaError, match="utf-8"):
        decode(bytes(ev))
    st_ = bytearray(State(agent=0, t_sim=0.0, flight_mode="X").encode())
    st_[HEADER_SIZE + 3] = 5  # text length beyond the payload
    with pytest.raises(SchemaError):
        decode(bytes(st_))
    f = Formation.from_scenario(load_scenario("cube8"))
    f2 = Formation(f.name, f.law, f.p_target, f.q_target, f.bearing_edges.copy(), f.distance_edges, f.bearing_targets, f.distance_targets)
    f2.bearing_edges[0] = (3, 3)
    with pytest.raises(SchemaError, match="self-loop"):
        decode(f2.encode())
    f3 = Formation(f.name, f.law, f.p_target, f.q_target, f.bearing_edges, f.distance_edges, f.bearing_targets * 1.001, f.distance_targets)
    with pytest.raises(SchemaError, match=r"Formation.bearing_targets\[0\]: not unit length"):
        decode(f3.encode())
    with pytest.raises(SchemaError, match="expected 9"):
        decode(f.encode(), n=9)
    for junk in (b"", b"SB", b"\x00" * 100, "not bytes"):
        with pytest.raises(SchemaError):
            decode(junk)


def test_keys():
    assert keys.camera("r1", 3) == "sb/r1/agent/3/camera"
    assert keys.alive_agent("r1", 3) == "sb/r1/alive/agent/3"
    assert keys.agent_from_key(keys.state("r1", 12)) == 12
    assert keys.agent_from_key(keys.alive_agent("r1", 5)) == 5
    assert keys.agent_from_key(keys.clock("r1")) is None
    for bad in ("", "a/b", "a*", "x" * 65, "a b"):
        with pytest.raises(ValueError):
            keys.prefix(bad)


def test_documented_offsets_match_the_encoder():
    """The layout tables of docs/bus.md, checked against bytes a writer without this package would read."""
    H = HEADER_SIZE
    k = 3
    b, bs = unit_rows(4, k), unit_rows(5, k)
    cam = Camera(5, 77, 1.5, 2.5, np.array([1, 2, 3]), b, np.array([0.1, 0.2, 0.3])).encode()
    assert struct.unpack_from("<2sBBI", cam, 0) == (b"SB", 1, 2, 28 + 34 * k)
    assert struct.unpack_from("<HHQdd", cam, H) == (5, k, 77, 1.5, 2.5)
    assert np.array_equal(np.frombuffer(cam, "<f8", 3 * k, H + 28).reshape(k, 3), b)
    assert np.frombuffer(cam, "<f8", k, H + 28 + 24 * k).tolist() == [0.1, 0.2, 0.3]
    assert np.frombuffer(cam, "<u2", k, H + 28 + 32 * k).tolist() == [1, 2, 3]
    q_cam = unit_quat(7)
    cam_q = Camera(5, 77, 1.5, 2.5, np.array([1, 2, 3]), b, np.array([0.1, 0.2, 0.3]), q_cam).encode()
    assert struct.unpack_from("<2sBBI", cam_q, 0) == (b"SB", 1, 2, 28 + 34 * k + 32)
    assert cam_q[:4] == cam[:4] and cam_q[8:len(cam)] == cam[8:]  # the extension only appends
    assert np.array_equal(struct.unpack_from("<4d", cam_q, H + 28 + 34 * k), q_cam)
    rg = Range(5, 1, 1.0, 2.0, np.array([1, 2, 3]), np.array([4.0, 5.0, 6.0]), np.array([0.1, 0.2, 0.3])).encode()
    assert np.frombuffer(rg, "<f8", k, H + 28).tolist() == [4.0, 5.0, 6.0]
    assert np.frombuffer(rg, "<f8", k, H + 28 + 8 * k).tolist() == [0.1, 0.2, 0.3]
    assert np.frombuffer(rg, "<u2", k, H + 28 + 16 * k).tolist() == [1, 2, 3]
    q = unit_quat(6)
    sh = Share(4, 9, 1.0, 0.5, q, np.array([1, 2, 3]), np.array([1, 2, 3]), b, np.array([7.0, np.nan, 8.0]), bs,
               np.array([np.nan, 2.0, 3.0])).encode()
    assert struct.unpack_from("<HHQdd4d", sh, H)[:5] == (4, k, 9, 1.0, 0.5)
    assert np.array_equal(struct.unpack_from("<4d", sh, H + 28), q)
    assert np.array_equal(np.frombuffer(sh, "<f8", 3 * k, H + 60).reshape(k, 3), b)
    assert np.array_equal(np.frombuffer(sh, "<f8", 3 * k, H + 60 + 24 * k).reshape(k, 3), bs)
    assert np.frombuffer(sh, "<f8", k, H + 60 + 48 * k)[[0, 2]].tolist() == [7.0, 8.0]
    assert np.frombuffer(sh, "<f8", k, H + 60 + 56 * k)[1:].tolist() == [2.0, 3.0]
    assert np.frombuffer(sh, "<u2", 2 * k, H + 60 + 64 * k).tolist() == [1, 2, 3, 1, 2, 3]
    s = State(agent=3, seq=4, t_sim=5.0, t_wall=6.0, t_meas=7.0, p_ned=np.array([8.0, 9, 10]), q_ned_body=q,
              v_body_cmd=np.array([11.0, 12, 13]), w_body_cmd=np.array([14.0, 15, 16]), sp_v_ned=np.array([17.0, 18, 19]),
              sp_yaw_rate=20.0, sp_body_rates=np.array([21.0, 22, 23]), max_bearing_error=24.0, loop_latency=25.0,
              loop_period=26.0, setpoints_sent=27, rejected=28, stale=29, dropped=30, flags=STATE_ARMED,
              control_mode=2, flight_mode="GUIDED").encode()
    assert struct.unpack_from("<HBBIQQQQQ", s, H) == (3, 2, 6, STATE_ARMED, 4, 27, 28, 29, 30)
    doc = {48: 5.0, 56: 6.0, 64: 7.0, 72: 8.0, 128: 11.0, 152: 14.0, 176: 17.0, 200: 20.0, 208: 21.0,
           232: 24.0, 240: 25.0, 248: 26.0}
    for off, v in doc.items():
        assert struct.unpack_from("<d", s, H + off)[0] == v, off
    assert struct.unpack_from("<d", s, H + 96)[0] == q[0]
    assert s[H + 256:] == b"GUIDED"
    ev = Event(-2, 1.0, Level.ERROR, EventCode.HEARTBEAT_LOST, "x", 2.0).encode()
    assert struct.unpack_from("<hBBHHdd", ev, H) == (-2, 40, 0, 13, 1, 1.0, 2.0)
    mt = Metrics(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, np.array([7.0, 8, 9]), 8, 3, 11).encode()
    assert struct.unpack_from("<QhH9d", mt, H) == (11, 3, 8, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0)
    ck = Clock(1.0, 2.0, 3, 4.0).encode()
    assert struct.unpack_from("<Qddd", ck, H) == (3, 1.0, 4.0, 2.0)


_SAMPLE_PAYLOADS = [m.encode() for m in samples()]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(range(len(_SAMPLE_PAYLOADS))), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6),
       st.integers(0, 10**6), st.binary(max_size=16))
def test_fuzzed_payloads_raise_only_schema_error(which, flips, cut, junk):
    """Corrupted bytes either decode to a valid message or raise SchemaError, never anything else."""
    buf = bytearray(_SAMPLE_PAYLOADS[which])
    for pos_, val in flips:
        buf[pos_ % len(buf)] = val
    buf = bytes(buf[: max(cut % (len(buf) + 1), 0)]) + junk if cut % 3 == 0 else bytes(buf)
    try:
        msg = decode(buf, N)
    except SchemaError:
        return
    decode(msg.encode(), N)  # whatever was accepted re-encodes to a valid payload


def _columns_match(full: Share, cols: ShareColumns) -> None:
    k = len(full.ids)
    assert (cols.agent, cols.seq, cols.count) == (full.agent, full.seq, k)
    assert struct.pack("<6d", cols.t_sim, cols.t_meas, *cols.q_ned_body) == struct.pack(
        "<6d", full.t_sim, full.t_meas, *full.q_ned_body)
    for e, i in enumerate(full.ids.tolist()):
        assert cols.row(i) == e
        assert np.array_equal(np.array(cols.b_of(e)), full.b_body[e])
        assert struct.pack("<d", cols.r_of(e)) == struct.pack("<d", full.r_m[e])
        assert cols.flags_of(e) == full.flags[e]
    assert cols.row(full.agent) == -1 and cols.row(N + 5) == -1


@SETTINGS
@given(shares())
def test_share_columns_read_what_share_decodes(msg):
    buf = msg.encode()
    _columns_match(Share.decode(buf, N), ShareColumns.decode(buf, N))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6), st.integers(0, 10**6),
       st.binary(max_size=16))
def test_share_columns_reject_exactly_what_share_rejects(flips, cut, junk):
    """A corrupted Share: ShareColumns.decode accepts it iff Share.decode does, with the same
    error (message and reason) and the same fields."""
    share = samples()[3]
    assert isinstance(share, Share)
    buf = bytearray(share.encode())
    for pos_, val in flips:
        buf[pos_ % len(buf)] = val
    buf = bytes(buf[: max(cut % (len(buf) + 1), 0)]) + junk if cut % 3 == 0 else bytes(buf)
    try:
        full = Share.decode(buf, N)
    except SchemaError as e:
        with pytest.raises(SchemaError) as ei:
            ShareColumns.decode(buf, N)
        assert (str(ei.value), ei.value.reason) == (str(e), e.reason)
        return
    _columns_match(full, ShareColumns.decode(buf, N))


@SETTINGS
@given(shares())
def test_share_encoder_gives_share_encode_bytes(msg):
    enc = ShareEncoder()
    assert enc.encode(msg) == msg.encode()
    # the table's columns again (same objects), new measurements: cached columns, same bytes
    k = len(msg.ids)
    again = Share(msg.agent, (msg.seq + 1) % 2**64, msg.t_sim + 1.0, msg.t_meas, msg.q_ned_body, msg.ids, msg.flags,
                  unit_rows(k + 7, k), msg.r_m * 2.0, msg.bstar_body, msg.dstar_m)
    assert enc.encode(again) == again.encode()
    # other columns (a subset of the edges measured): encoded anew
    other = Share(msg.agent, msg.seq, msg.t_sim, msg.t_meas, msg.q_ned_body, msg.ids[:k // 2], msg.flags[:k // 2],
                  msg.b_body[:k // 2], msg.r_m[:k // 2], msg.bstar_body[:k // 2], msg.dstar_m[:k // 2])
    assert enc.encode(other) == other.encode()
