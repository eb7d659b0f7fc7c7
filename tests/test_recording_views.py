"""Every view of the recording blueprint selects the data it is meant to show, in rerun 0.41's
query language (a plain path or a trailing `/**`: no other wildcard is supported), for
recordings written by the recorder's own code (`RecorderCore`, fed a rehearsal's traffic made
from a simulation: tests/recording_traffic.py) of cube8, tetra4-mixed and lattice100, and for
`simulate --rrd` recordings. The real viewer's pixels are checked in test_viewer.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers import simulator
from controllers.scenario import load_scenario

from recording_traffic import PRE_POSE_S, record_like_a_rehearsal

pytestmark = pytest.mark.timeout(300)
SCENARIOS = ("cube8", "tetra4-mixed", "lattice100")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("views")
    out = {}
    for name in SCENARIOS:
        sc = load_scenario(name)
        path = d / f"{name}.rrd"
        summary, res = record_like_a_rehearsal(sc, path, duration=2.0 if sc.n > 20 else 3.0)
        out[name] = (sc, path, summary, len(res.times))
    return out


def test_queries_use_only_what_rerun_supports():
    from swarm_bridge.recording import layout as L

    for bus in (True, False):
        for name, cls, origin, exprs in L.view_queries(L.blueprint(bus=bus)):
            for e in exprs:
                path = e.lstrip("+- ")
                assert "*" not in path.removesuffix("/**"), (name, e)
    with pytest.raises(ValueError):
        L.query_matches(["+ /agents/*/setpoint"], "/agents", "/agents/1/setpoint")


def test_query_matches_follows_rerun_rules():
    from swarm_bridge.recording import layout as L

    q = ["+ /world/**", "- /world/trails", "+ /metrics/log10"]
    assert L.query_matches(q, "/world", "world/agents/3")
    assert L.query_matches(q, "/world", "/world")  # /x/** includes /x itself
    assert not L.query_matches(q, "/world", "/world/trails")  # excluded, more specific
    assert L.query_matches(q, "/world", "/world/trails/x")  # the exclusion is not recursive
    assert L.query_matches(q, "/world", "/metrics/log10") and not L.query_matches(q, "/world", "/metrics/log10/x")
    assert not L.query_matches(q, "/world", "/worlds")
    assert L.query_matches(["+ $origin/**"], "/setpoints", "/setpoints/7")


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_view_shows_its_data(recordings, name):
    from swarm_bridge.recording import review as RV

    sc, path, summary, T = recordings[name]
    assert summary["logged"]["state"] == sc.n * T and summary["logged"]["metrics"] == T
    rec = RV.load(path)
    assert RV.review(rec)["states"] == sc.n * T
    views = RV.view_entities(rec)
    n = sc.n
    for view, paths in views.items():
        assert paths, f"{name}: view {view!r} selects no entity with data"
    by = {v.split(" ")[0]: set(p) for v, p in views.items()}
    # the per-agent plots hold every agent, the 3D view every layer of every agent
    for key, fmt in (("setpoints", "/setpoints/{}"), ("loop", "/latency/{}"), ("link:", "/link/{}")):
        assert {fmt.format(i) for i in range(n)} <= by[key], key
    world = by["world"]
    assert {f"/world/agents/{i}" for i in range(n)} <= world
    assert {f"/world/bearings/desired/{i}" for i in range(n)} <= world
    assert {f"/world/bearings/measured/{i}" for i in range(n) if np.any(sc.bearing_edges[:, 0] == i)} <= world
    assert {"/world/trails", "/world/formation/edges", "/world/target/points", "/world/target/edges"} <= world
    assert "/metrics/log10" in by["formation"]
    assert by["events"] >= {"/events/agent/0", "/events/recorder"}
    # nothing drawn under the world before an agent's first pose: no arrows, axes or labels
    import pyarrow as pa

    for path in world:
        for rb in rec.batches(path):
            for c in ("Arrows3D:vectors", "Points3D:positions", "TransformAxes3D:axis_length"):
                if c in rb.schema.names and "sim_time" in rb.schema.names and path != "/world/target/points":
                    tt = rb.column("sim_time").cast(pa.int64()).to_numpy() * 1e-9
                    has = np.asarray(rb.column(c).is_valid())
                    assert np.all(tt[has] >= PRE_POSE_S - 1e-9), (path, c)


@pytest.mark.parametrize("name", SCENARIOS)
def test_simulation_recording_views(tmp_path, name):
    from swarm_bridge.recording import layout as L, review as RV, sim_log

    sc = load_scenario(name)
    res = simulator.simulate_scenario(sc, duration=1.0, trajectory=True)
    path = sim_log.log_simulation(res, sc, tmp_path / "sim.rrd")
    views = RV.view_entities(RV.load(path), L.blueprint(bus=False))
    assert len(views) == 4
    for view, paths in views.items():
        assert paths, f"{name}: view {view!r} selects no entity with data"


def _static(rec, path, component):
    for rb in rec.batches(path):
        if component in rb.schema.names and "sim_time" not in rb.schema.names:
            return rb.column(component).to_pylist()[0]
    return None


def test_layers_are_told_apart_and_labels_do_not_collide(recordings):
    """Measured vs desired arrows and formation vs target edges differ in colour and radius
    (static styling, one toggle per subtree); the target's labels are stored but not shown, so
    an agent's label `i` is never covered by `i*` at convergence."""
    from swarm_bridge.recording import review as RV

    sc, path, _, _ = recordings["cube8"]
    rec = RV.load(path)
    styles = {}
    for layer, comp in (("/world/bearings/measured/0", "Arrows3D"), ("/world/bearings/desired/0", "Arrows3D"),
                        ("/world/formation/edges", "LineStrips3D"), ("/world/target/edges", "LineStrips3D")):
        styles[layer] = (_static(rec, layer, f"{comp}:colors"), _static(rec, layer, f"{comp}:radii"))
        assert None not in styles[layer], layer
    m, d = styles["/world/bearings/measured/0"], styles["/world/bearings/desired/0"]
    f, t = styles["/world/formation/edges"], styles["/world/target/edges"]
    assert m[0] != d[0] and m[1][0] > 2 * d[1][0]
    assert f[0] != t[0] and f[1][0] > 2 * t[1][0]
    assert _static(rec, "/world/target/points", "Points3D:show_labels") == [False]
    labels = rec.column("/world/target/points", "Points3D:labels")
    assert labels and labels[-1] == [f"{i}*" for i in range(sc.n)]
    agent_labels = [v for v in rec.column("/world/agents/3", "Points3D:labels") if v]
    assert agent_labels == [["3"]]  # one row, at the first pose
