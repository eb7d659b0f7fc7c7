"""A cube8 formation across three hosts built as network namespaces (swarm_bridge.netns): the
ground station (router, recorder, monitor, SITL) and two agent hosts (a router and 4 agents
each), routers linked over veth pairs (mutual TLS from the run's CA, access control on every
router), MAVLink over each host's separate vehicle link.

(a) converged as on one host, every message the recorder received logged, the recording reviews
    as converged; (b) one agent host's network down for 5 s: its agents hold (stale) while their
    MAVLink keeps its pace, the other host's agents and the SITL go on, the swarm reconverges,
    the partition is in the summary; (c) the ground-station router restarted: agents hold and
    resume; (d) an agent host lost (every process SIGKILLed): reported, the rest go on.

Each test makes its own namespaces (unique names) and removes them in a `finally`, with every
process the run started; bounded by pytest-timeout and the run's own wall guards. Skipped only
where `ip netns add` is refused (no CAP_NET_ADMIN).
"""

from __future__ import annotations

import math
import os
import time

import pytest

from swarm_bridge.multihost import HostsConfig, MultiHostRehearsal
from swarm_bridge.netns import NetnsLab, netns_available

pytestmark = pytest.mark.timeout(240)

RATE_HZ = 50.0  # cube8 [control] rate_hz: one tick (and setpoint) per period
TOL = 1e-3  # cube8 [sim] tolerance


@pytest.fixture
def lab(tmp_path, monkeypatch):
    reason = netns_available()
    if reason:
        pytest.skip(f"network namespaces unavailable here: {reason}")
    monkeypatch.setenv("HOME", str(tmp_path))  # rerun writes analytics state under HOME
    lab = NetnsLab(k=2)
    lab.create()
    try:
        yield lab
    finally:
        lab.destroy()
        left = [h.ns for h in lab.hosts.values() if os.path.exists(f"/run/netns/{h.ns}")]
        assert not left, f"namespaces left behind: {left}"


def _cfg(tmp_path, **kw) -> HostsConfig:
    return HostsConfig("cube8", agent_hosts=2, run_dir=str(tmp_path / "run"), **kw)


def _agents(st: dict, ids) -> dict[int, dict]:
    return {i: st["agents"][str(i)] for i in ids if str(i) in st.get("agents", {})}


def _run_to_end(mh: MultiHostRehearsal) -> None:
    """Run for the rest of the duration; no process exited on its own (every exit code is from
    the stop path, 0)."""
    mh.run()
    died = {c.name: c.poll() for c in mh.sup.exited_unexpectedly() if c.name not in mh.killed}
    assert not died, f"exited on their own: {died}"


def _stopped_summary(mh: MultiHostRehearsal, converged: bool = True) -> dict:
    """The stopped run's summary: no child left, no error, and (converged) the formation converged."""
    s = mh.summary()
    assert not [c.name for c in mh.sup.children if c.group_alive()]
    assert s.get("error") is None, s.get("error")
    if converged:
        assert s["converged"] is True and s["bearing_error"] < TOL
    return s


def test_cube8_converges_across_three_hosts(lab, tmp_path):
    from swarm_bridge.recording.review import load, review

    with MultiHostRehearsal(_cfg(tmp_path, duration=20.0), lab) as mh:
        _run_to_end(mh)
    s = _stopped_summary(mh)
    assert s["bus_links"] == "mutual TLS + access control"
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    # every message the recorder received was logged; every State the agents published arrived
    assert s["recorder_lost"] == 0 and s["recorder_received"] == s["recorder_logged"] > 0
    assert s["states_published"] == s["states_received"] == s["recorder_state_received"] == s["recorder_state_logged"]
    assert s["reporting_gaps"] == [] and s["agents_lost"] == []
    # the recording of the run reviews as converged (the monitor's Metrics are in it)
    r = review(load(s["rrd"]))
    assert r["converged"] is True and r["time_to_converge"] == pytest.approx(s["time_to_converge"], abs=0.11)


def test_partition_of_one_host_holds_it_and_reconverges(lab, tmp_path):
    h1 = lab.agent_hosts[0]
    with MultiHostRehearsal(_cfg(tmp_path, duration=40.0), lab) as mh:
        ids1, ids2 = mh.placement[h1], mh.placement[lab.agent_hosts[1]]
        # partition before convergence, so reconverging means something
        assert mh.wait_status(lambda st: st.get("sim_elapsed", 0) >= 2.0, 60)
        before = mh.status()
        lab.set_link(h1, up=False)
        t_down = time.monotonic()
        try:
            time.sleep(2.0)
            mid = mh.status()
            time.sleep(3.0 - (time.monotonic() - t_down - 2.0))
            late = mh.status()
        finally:
            lab.set_link(h1, up=True)
        down_s = time.monotonic() - t_down
        # the other host's agents, the SITL and the monitor went on during the partition
        a_mid, a_late = _agents(mid, ids2), _agents(late, ids2)
        assert all(a_late[i]["t_sim"] - a_mid[i]["t_sim"] > 2.0 for i in ids2), (a_mid, a_late)
        assert late["n_reporting"] == len(ids2)
        # h1's agents come back with counters that kept running
        assert mh.wait_status(lambda st: all(a["t_sim"] > late["t_sim_clock"] for a in _agents(st, ids1).values()), 30)
        after = mh.status()
        b1, a1 = _agents(before, ids1), _agents(after, ids1)
        for i in ids1:
            # MAVLink kept its pace: setpoints every period of wall time while held (rate x the
            # partition, less the ~1 s before a stalled clock switches to wall-clock holds)
            assert a1[i]["setpoints_sent"] - b1[i]["setpoints_sent"] >= RATE_HZ * (down_s - 1.5) * 0.8, (b1[i], a1[i])
            # ... and those ticks were holds for stale measurements
            assert a1[i]["stale"] - b1[i]["stale"] >= RATE_HZ * (down_s - 1.5) * 0.8, (b1[i], a1[i])
        _run_to_end(mh)
    s = _stopped_summary(mh)
    assert s["time_to_converge"] > before["t_sim_clock"] - s["t_control_start"]
    # the partition is in the summary: a gap with only the other host's agents reporting
    gaps = [g for g in s["reporting_gaps"] if g["n_reporting_min"] == len(ids2)]
    assert gaps and max(g["t_end"] - g["t_start"] for g in gaps) >= down_s - 2.0, s["reporting_gaps"]
    assert s["recorder_lost"] == 0 and s["recorder_received"] == s["recorder_logged"]
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert s["sitl_effective_speedup"] > 0.9  # the vehicle loop never stalled on the bus


def test_ground_station_router_restart(lab, tmp_path):
    with MultiHostRehearsal(_cfg(tmp_path, duration=35.0), lab) as mh:
        assert mh.wait_status(lambda st: st.get("sim_elapsed", 0) >= 3.0, 60)
        before = mh.status()
        mh.restart_router("gs", down_s=1.0)
        t_back = time.monotonic()
        # every agent reports again through the new router (the clients and routers reconnect)
        assert mh.wait_status(lambda st: st.get("t_sim_clock") and all(
            a["t_sim"] > before["t_sim_clock"] + 1.0 for a in _agents(st, range(8)).values())
            and len(st["agents"]) == 8, 30), mh.status()
        after = mh.status()
        held = [i for i in range(8) if after["agents"][str(i)]["stale"] > before["agents"][str(i)]["stale"]]
        assert held == list(range(8)), (before["agents"], after["agents"])  # all held while the bus was gone
        _run_to_end(mh)
    s = _stopped_summary(mh)
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert time.monotonic() - t_back < 200


def test_agent_host_lost_is_reported_and_the_rest_go_on(lab, tmp_path):
    h2 = lab.agent_hosts[1]
    with MultiHostRehearsal(_cfg(tmp_path, duration=12.0), lab) as mh:
        ids1, ids2 = mh.placement[lab.agent_hosts[0]], mh.placement[h2]
        assert mh.wait_status(lambda st: st.get("sim_elapsed", 0) >= 3.0, 60)
        killed = mh.kill_host(h2)
        assert sorted(killed) == sorted([f"router-{h2}"] + [f"agent{i}" for i in ids2])
        assert mh.wait_status(lambda st: set(st["agents_alive"]) == set(ids1), 10), mh.status()
        t_kill = mh.status()["t_sim_clock"]
        _run_to_end(mh)
        st = mh.status()
        # the other host's agents are still flying and reporting
        assert all(a["t_sim"] > t_kill + 5.0 for a in _agents(st, ids1).values())
    s = _stopped_summary(mh, converged=False)
    assert s["agents_lost"] == ids2 and s["peer_lost_events"] >= len(ids2)
    assert s["reporting_gaps"] and s["reporting_gaps"][-1]["n_reporting_min"] == len(ids1)
    assert all(s["exit_codes"][f"agent{i}"] == 0 for i in ids1), s["exit_codes"]
    assert math.isfinite(s["bearing_error"])
