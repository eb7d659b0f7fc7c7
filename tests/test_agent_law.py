"""Per-agent law == row i of the stacked law (1e-12, algebraically equal paths), all laws,
with and without distance edges, SE(3) and R^3 x S^1; validated constructor rejects bad input."""

import numpy as np
import pytest

from controllers import agent_law, laws, so3

LAW_NAMES = ["gradient", "bearing_only", "paper_literal"]


@pytest.fixture(autouse=True, params=["dense", "bincount"])
def kernel_path(request, monkeypatch):
    """Compare against both stacked kernels (laws._SMALL switches small graphs to dense)."""
    if request.param == "bincount":
        monkeypatch.setattr(laws, "_SMALL", 0)
    return request.param


def _random_problem(seed, n=7, with_distance=True, yaw_only=False):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * 3.0
    if yaw_only:
        R = so3.yaw_matrix(rng.uniform(-np.pi, np.pi, n))
    else:
        R = so3.exp(rng.normal(size=(n, 3)) * 1.5)
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    pick = rng.random(len(pairs)) < 0.5
    be = np.array([e for e, k in zip(pairs, pick) if k])
    bt = rng.normal(size=(len(be), 3))
    bt /= np.linalg.norm(bt, axis=1, keepdims=True)
    if with_distance:
        de = np.array([(0, 1), (2, 0), (3, 4), (5, 0), (6, 2)])
        dt = rng.uniform(1.0, 4.0, len(de))
    else:
        de, dt = None, None
    return p, R, be, bt, de, dt


def _assert_row_equal(got, want):
    # algebraically equal: round-off relative to the magnitude of the row
    scale = max(1.0, float(np.max(np.abs(want))))
    assert np.all(np.isfinite(got))
    assert np.max(np.abs(got - want)) <= 1e-12 * scale, (got, want)


@pytest.mark.parametrize("law", LAW_NAMES)
@pytest.mark.parametrize("with_distance", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_agent_velocity_equals_stacked_row(law, with_distance, seed):
    p, R, be, bt, de, dt = _random_problem(seed, with_distance=with_distance)
    v, w = laws.LAWS[law](p, R, be, bt, de, dt, k_bearing=1.3, k_distance=0.7)
    for i in range(len(p)):
        x = agent_law.agent_inputs_from_state(p, R, be, bt, de, dt, i=i)
        vi, wi = agent_law.agent_velocity(x, law, k_bearing=1.3, k_distance=0.7)
        _assert_row_equal(vi, v[i])
        _assert_row_equal(wi, w[i])


@pytest.mark.parametrize("law", LAW_NAMES + ["range_squared"])
@pytest.mark.parametrize("with_distance", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_agent_velocity_small_equals_agent_velocity(law, with_distance, seed):
    """The plain-float path (the agent's tick) equals the vectorized one to round-off, every law
    (and a registered one scaling by 1/r^2), with dropped edges (some agents have none of a kind)."""
    from controllers import law_registry

    if law == "range_squared":
        law_registry.register(law_registry.LawSpec("range_squared", range_exponent=2))
    try:
        p, R, be, bt, de, dt = _random_problem(seed, with_distance=with_distance)
        keep = np.random.default_rng(seed + 10).random(len(be)) < 0.7
        for i in range(len(p)):
            x = agent_law.agent_inputs_from_state(p, R, be[keep], bt[keep], de, dt, i=i)
            v, w = agent_law.agent_velocity(x, law, k_bearing=1.3, k_distance=0.7)
            vs, ws = agent_law.agent_velocity_small(x, law, k_bearing=1.3, k_distance=0.7)
            assert vs.shape == ws.shape == (3,)
            _assert_row_equal(vs, v)
            _assert_row_equal(ws, w)
            rv, rr = agent_law.agent_velocity_r3s1(x, law, 1.3, 0.7, small=True), agent_law.agent_velocity_r3s1(x, law, 1.3, 0.7)
            _assert_row_equal(rv[0], rr[0])
            _assert_row_equal(np.array([rv[1]]), np.array([rr[1]]))
            # the multirotor tick: level frames from the edge lists == level_inputs, then the law
            bl_out, bl_in = x.bstar_out[:, ::-1].copy(), x.bstar_in[:, ::-1].copy()  # some other unit targets
            lev = agent_law.level_inputs(x, bl_out, bl_in)
            want_v, want_yaw = agent_law.agent_velocity_r3s1(lev, law, 1.3, 0.7)
            edges = agent_law.level_edges(
                x.R_i.tolist(), list(zip(x.b_out.tolist(), x.r_out.tolist(), x.bstar_out.tolist())),
                list(zip(x.b_dist_out.tolist(), x.r_dist_out.tolist(), x.dstar_out.tolist())),
                list(zip(x.R_in.tolist(), x.b_in.tolist(), x.r_in.tolist(), x.bstar_in.tolist())),
                list(zip(x.R_dist_in.tolist(), x.b_dist_in.tolist(), x.r_dist_in.tolist(), x.dstar_in.tolist())),
                bl_out.tolist(), bl_in.tolist())
            got_v, got_w = agent_law.agent_velocity_edges(law, 1.3, 0.7, *edges)
            _assert_row_equal(np.array(got_v), want_v)
            _assert_row_equal(np.array([got_w[2]]), np.array([want_yaw]))
    finally:
        law_registry.unregister("range_squared")


@pytest.mark.parametrize("law", LAW_NAMES)
@pytest.mark.parametrize("with_distance", [False, True])
def test_agent_velocity_r3s1_equals_stacked_row(law, with_distance):
    rng = np.random.default_rng(5)
    p, _, be, _, de, dt = _random_problem(3, with_distance=with_distance)
    n = len(p)
    yaw = rng.uniform(-np.pi, np.pi, n)
    p_target = rng.normal(size=(n, 3)) * 2.0
    bt_level = laws.level_bearing_targets(p_target, rng.uniform(-np.pi, np.pi, n), be)
    v, yaw_rate = laws.LAWS_R3S1[law](p, yaw, be, bt_level, de, dt, k_bearing=0.9, k_distance=1.1)
    Rz = so3.yaw_matrix(yaw)
    for i in range(n):
        x = agent_law.agent_inputs_from_state(p, Rz, be, bt_level, de, dt, i=i)
        vi, ri = agent_law.agent_velocity_r3s1(x, law, k_bearing=0.9, k_distance=1.1)
        _assert_row_equal(vi, v[i])
        _assert_row_equal(np.array([ri]), yaw_rate[i : i + 1])


def test_level_inputs_derotates_full_attitudes_to_the_r3s1_row():
    # A tilted multirotor: body-frame bearings under full attitudes, de-rotated by roll and
    # pitch, give the same command as the R^3 x S^1 law at the yaw-only attitudes.
    rng = np.random.default_rng(11)
    p, _, be, _, de, dt = _random_problem(4)
    n = len(p)
    roll, pitch, yaw = rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), rng.uniform(-np.pi, np.pi, n)
    R_full = so3.euler_zyx_to_matrix(roll, pitch, yaw)
    bt_level = laws.level_bearing_targets(rng.normal(size=(n, 3)), rng.uniform(-np.pi, np.pi, n), be)
    v, yaw_rate = laws.gradient_r3s1(p, yaw, be, bt_level, de, dt)
    for i in range(n):
        x_full = agent_law.agent_inputs_from_state(p, R_full, be, bt_level, de, dt, i=i)
        x = agent_law.level_inputs(x_full)  # targets already level-frame
        vi, ri = agent_law.agent_velocity_r3s1(x, "gradient")
        _assert_row_equal(vi, v[i])
        _assert_row_equal(np.array([ri]), yaw_rate[i : i + 1])


def test_missing_measurement_equals_stacked_with_dropout_weight():
    # Leaving an edge out of agent i's arrays is the per-agent form of a 0 dropout weight.
    p, R, be, bt, de, dt = _random_problem(6)
    b, r = laws.bearing_measurements(p, R, be)
    wgt = np.ones(len(be))
    drop = int(np.flatnonzero(be[:, 0] == 0)[0])  # one of agent 0's own edges
    wgt[drop] = 0.0
    u_d = laws.bearing_measurements(p, R, de)
    v, w = laws.from_measurements("gradient", R, be, b, r, bt, de, u_d[0] * u_d[1][:, None], dt,
                                  bearing_weight=wgt)
    x = agent_law.agent_inputs_from_state(p, R, np.delete(be, drop, 0), np.delete(bt, drop, 0), de, dt, i=0)
    vi, wi = agent_law.agent_velocity(x, "gradient")
    _assert_row_equal(vi, v[0])
    _assert_row_equal(wi, w[0])


def test_bearing_only_needs_no_range():
    p, R, be, bt, de, dt = _random_problem(7, with_distance=False)
    v, w = laws.bearing_only(p, R, be, bt)
    x = agent_law.agent_inputs_from_state(p, R, be, bt, i=2)
    x.r_out = np.full_like(x.r_out, np.nan)
    x.r_in = np.full_like(x.r_in, np.nan)
    vi, wi = agent_law.agent_velocity(x, "bearing_only")
    _assert_row_equal(vi, v[2])
    _assert_row_equal(wi, w[2])


def test_isolated_agent_gets_zero_command():
    x = agent_law.AgentInputs(0, np.eye(3))
    for law in LAW_NAMES:
        v, w = agent_law.agent_velocity(x, law)
        assert np.array_equal(v, np.zeros(3)) and np.array_equal(w, np.zeros(3))


def test_checked_constructor_accepts_good_and_names_bad_fields():
    p, R, be, bt, de, dt = _random_problem(8)
    x = agent_law.agent_inputs_from_state(p, R, be, bt, de, dt, i=0)
    kw = {f: getattr(x, f) for f in x.__dataclass_fields__ if f not in ("i", "R_i")}
    y = agent_law.AgentInputs.checked(0, x.R_i, **kw)
    np.testing.assert_array_equal(agent_law.agent_velocity(y)[0], agent_law.agent_velocity(x)[0])
    bad = dict(kw, b_out=kw["b_out"][:, :2])
    with pytest.raises(ValueError, match="b_out"):
        agent_law.AgentInputs.checked(0, x.R_i, **bad)
    bad = dict(kw, r_in=-kw["r_in"])
    with pytest.raises(ValueError, match="r_in"):
        agent_law.AgentInputs.checked(0, x.R_i, **bad)
    bad = dict(kw, R_in=kw["R_in"] * 2.0)
    with pytest.raises(ValueError, match="R_in"):
        agent_law.AgentInputs.checked(0, x.R_i, **bad)
    bad = dict(kw, bstar_out=kw["bstar_out"] * np.nan)
    with pytest.raises(ValueError, match="bstar_out"):
        agent_law.AgentInputs.checked(0, x.R_i, **bad)
    with pytest.raises(ValueError, match="unknown"):
        agent_law.AgentInputs.checked(0, x.R_i, bogus=1)
    with pytest.raises(ValueError, match="unknown law"):
        agent_law.agent_velocity(x, "nope")
