"""Adding a law is one registration: laws that exist only in this test, registered in
controllers.law_registry, run in both stacked kernels, the measured-sensor path, the simulator
and the per-agent law, and match the registry's equation evaluated edge by edge."""

import math

import numpy as np
import pytest

from controllers import agent_law, law_registry, laws, simulator, so3
from controllers.law_registry import LawSpec
from controllers.measurement import SensorSpec

TEST_LAWS = [
    LawSpec("inverse_square_test", range_exponent=2, summary="edge scale 1/r^2 (test only)"),
    LawSpec("tail_only_test", range_exponent=0, head_terms=False, summary="no 1/r, no head terms (test only)"),
]


@pytest.fixture(params=TEST_LAWS, ids=lambda s: s.name)
def law(request):
    spec = law_registry.register(request.param)
    try:
        yield spec
    finally:
        law_registry.unregister(spec.name)


@pytest.fixture(params=["dense", "bincount"])
def kernel_path(request, monkeypatch):
    if request.param == "bincount":
        monkeypatch.setattr(laws, "_SMALL", 0)
    return request.param


def _problem(seed, n=6):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * 3.0
    R = so3.exp(rng.normal(size=(n, 3)) * 1.5)
    be = np.array([(i, j) for i in range(n) for j in range(n) if i != j and rng.random() < 0.6])
    bt = rng.normal(size=(len(be), 3))
    bt /= np.linalg.norm(bt, axis=1, keepdims=True)
    de = np.array([(0, 1), (2, 0), (3, 4)])
    dt = rng.uniform(1.0, 4.0, len(de))
    return p, R, be, bt, de, dt


def _reference(spec, p, R, be, bt, de, dt, kb=1.0, kd=1.0):
    """The registry's equation, one edge at a time, body-frame formulas."""
    n = len(p)
    v, w = np.zeros((n, 3)), np.zeros((n, 3))
    for (a, c), bstar in zip(be, bt):
        u = p[a] - p[c]
        r = np.linalg.norm(u)
        b = R[a].T @ (u / r)
        g = r ** -spec.range_exponent * (bstar - b * (b @ bstar))  # s P(b) b*
        v[a] += kb * g
        if spec.head_terms:
            v[c] -= kb * (R[c].T @ R[a]) @ g
        w[a] -= kb * np.cross(b, bstar)
    for (a, c), d in zip(de, dt):
        u = p[a] - p[c]
        e = 0.5 * (u @ u) - 0.5 * d * d
        v[a] -= kd * e * (R[a].T @ u)
        v[c] += kd * e * (R[c].T @ u)
    return v, w


def _close(got, want):
    scale = max(1.0, float(np.max(np.abs(want))))
    assert np.all(np.isfinite(got))
    assert np.max(np.abs(got - want)) <= 1e-12 * scale


@pytest.mark.parametrize("seed", [0, 1])
def test_registered_law_runs_in_both_kernels_and_matches_its_equation(law, kernel_path, seed):
    p, R, be, bt, de, dt = _problem(seed)
    assert law.name in laws.LAWS and law.name in law_registry.names()
    v, w = laws.LAWS[law.name](p, R, be, bt, de, dt, 1.3, 0.7)
    v_ref, w_ref = _reference(law, p, R, be, bt, de, dt, 1.3, 0.7)
    _close(v, v_ref)
    _close(w, w_ref)
    # the measured path (what the simulator runs with sensors) gives the same with exact data
    b, r = laws.bearing_measurements(p, R, be)
    bd, rd = laws.bearing_measurements(p, R, de)
    v2, w2 = laws.from_measurements(law.name, R, be, b, r, bt, de, bd * rd[:, None], dt, 1.3, 0.7)
    _close(v2, v)
    _close(w2, w)


@pytest.mark.parametrize("seed", [0, 1])
def test_registered_law_per_agent_equals_stacked_row(law, kernel_path, seed):
    p, R, be, bt, de, dt = _problem(seed)
    v, w = laws.LAWS[law.name](p, R, be, bt, de, dt, 1.3, 0.7)
    for i in range(len(p)):
        x = agent_law.agent_inputs_from_state(p, R, be, bt, de, dt, i=i)
        vi, wi = agent_law.agent_velocity(x, law.name, 1.3, 0.7)
        _close(vi, v[i])
        _close(wi, w[i])
    yaw = so3.yaw_of(R)
    v_l, yaw_rate = laws.LAWS_R3S1[law.name](p, yaw, be, bt, de, dt)
    x = agent_law.agent_inputs_from_state(p, so3.yaw_matrix(yaw), be, bt, de, dt, i=0)
    v0, r0 = agent_law.agent_velocity_r3s1(x, law.name)
    _close(v0, v_l[0])
    _close(np.array([r0]), yaw_rate[:1])


def test_registered_law_runs_in_the_simulator(law):
    p, R, be, bt, de, dt = _problem(3)
    step = 0.01
    res = simulator.simulate(p, R, be, bt, de, dt, law=law.name, duration=step, dt=step)
    assert res.law == law.name
    v, _ = laws.LAWS[law.name](p, R, be, bt, de, dt)
    # one explicit Euler step: p <- p + R v dt (the simulator's integrator, exactly)
    _close(res.p[0], p + np.einsum("nij,nj->ni", R, v) * step)
    # through the sensor model (a cone just under 360 deg sees everything): the measured path
    cone = SensorSpec(cos_half_fov=math.cos(math.radians(359.99) / 2.0))
    res_m = simulator.simulate(p, R, be, bt, de, dt, law=law.name, duration=step, dt=step, sensors=cone)
    _close(res_m.p[0], res.p[0])


def test_unregistered_law_is_unknown_everywhere():
    spec = law_registry.register(LawSpec("gone_test", range_exponent=1))
    law_registry.unregister(spec.name)
    p, R, be, bt, de, dt = _problem(0)
    assert "gone_test" not in laws.LAWS
    with pytest.raises(ValueError, match="unknown law"):
        simulator.simulate(p, R, be, bt, law="gone_test", duration=0.01, dt=0.01)
    with pytest.raises(ValueError, match="unknown law"):
        agent_law.agent_velocity(agent_law.agent_inputs_from_state(p, R, be, bt, i=0), "gone_test")
    with pytest.raises(ValueError, match="already registered"):
        law_registry.register(LawSpec("gradient"))
