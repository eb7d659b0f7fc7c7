"""Fault tests on one shared rehearsal (tetra4: SITL + 4 agent processes + the hub in this process).

In order, on the same running swarm (every child is stopped in the fixture's finally):
1. malformed zenoh payloads on agent 0's camera key -> dropped and counted in its State, it flies on;
2. agent 1 killed (SIGKILL) -> its vehicle leaves OFFBOARD after the offboard timeout and holds
   (zero velocity, seen by a MAVLink probe on its port) while the others keep sending finite setpoints;
   restarted -> it rejoins (ready, OFFBOARD again, its states flow, all agents reporting);
3. stale measurements (the SITL paused with SIGSTOP: no clock, no camera) -> every agent holds with
   the STALE flag; SIGCONT -> they resume;
4. the SITL killed -> every agent reports HEARTBEAT_LOST on the bus and exits with code 3.
"""

from __future__ import annotations

import os
import signal
import struct
import time

import numpy as np
import pytest
from waits import states_after

from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S
from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig

SPEEDUP = 1.0


@pytest.fixture(scope="module")
def rh(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    r = Rehearsal(RehearsalConfig("tetra4", speedup=SPEEDUP, duration=600.0, record=False,
                                  run_dir=str(tmp / "run"), ready_timeout=60.0))
    try:
        r.start()
        assert r.wait_until(lambda: r.t_first_row is not None, timeout=30), "no metrics rows"
        yield r
    finally:
        r.stop()
    # nothing left behind: every child we started has exited
    assert all(c.poll() is not None for c in r.sup.children)


def _probe(rh, i):
    from swarm_bridge.mavlink_link import VehicleLink

    link = VehicleLink(f"udpout:127.0.0.1:{rh.base_port + i}", source_system=200 + i)
    link.wait_heartbeat(10.0)
    return link


def _probe_until(link, pred, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        link.heartbeat_due()
        link.poll(wait_s=0.05)
        if pred(link):
            return True
    return False


def test_malformed_payloads_dropped_and_counted(rh):
    run = rh.run_id
    before = states_after(rh, 0, time.time(), k=1)
    def cam(b):
        return S.Camera(agent=0, seq=10**9, t_sim=0.0, t_wall_pub=time.time(), ids=np.array([1]),
                        b_body=np.array([b]), std_rad=np.array([0.0])).encode()

    assert S.decode(cam([1.0, 0.0, 0.0])).agent == 0  # the template itself is valid
    garbage = [
        b"",  # empty
        os.urandom(64),  # random bytes
        b"SB" + bytes([99, 2]) + struct.pack("<I", 0),  # wrong version
        b"SB" + bytes([1, 42]) + struct.pack("<I", 0),  # unknown message type
        b"SB" + bytes([1, 2]) + struct.pack("<I", 1000) + b"\0" * 10,  # truncated body
        S.Clock(seq=1, t_sim=1.0, t_wall=time.time(), speedup=1.0).encode(),  # valid, wrong type for the key
        cam([1.0, 0.0, 0.0])[:-5],  # a real camera message, truncated
        cam([2.0, 0.0, 0.0]),  # well-formed, but the bearing is not a unit vector
        cam([float("nan"), 0.0, 0.0]),  # NaN bearing
    ]
    for g in garbage:
        rh.hub.put(keys.camera(run, 0), g)  # through the hub
    t_sent = time.time()
    want = before.rejected + len(garbage)
    assert rh.wait_until(lambda: rh.last_state[0].rejected >= want and rh.last_state[0].t_wall > t_sent, 10), \
        f"agent 0 counted {rh.last_state[0].rejected - before.rejected} of {len(garbage)} malformed payloads"
    assert rh.last_state[0].rejected == want  # exactly those, nothing else
    assert rh.agent(0).running
    st = states_after(rh, 0, time.time(), k=5)
    assert np.all(np.isfinite(st.sp_v_ned)) and not st.flags & S.STATE_HOLD
    assert rh.summary()["payloads_rejected"] >= len(garbage)  # the rehearsal's link figure


def test_killed_agent_vehicle_holds_others_fly_then_it_rejoins(rh):
    victim = 1
    probe = _probe(rh, victim)
    try:
        assert _probe_until(probe, lambda l: l.mode_is_offboard(), 5), "vehicle 1 not in OFFBOARD before the kill"
        rh.agent(victim).stopping = True  # we kill it on purpose
        assert rh.agent(victim).signal_group(signal.SIGKILL)
        rh.agent(victim).popen.wait(timeout=5)
        t_kill = time.time()
        # PX4 offboard loss (COM_OF_LOSS_T 1 s sim) -> failsafe hold: mode leaves OFFBOARD, velocity -> 0
        assert _probe_until(probe, lambda l: not l.mode_is_offboard(), 2.0 / SPEEDUP + 5), \
            "vehicle 1 still OFFBOARD after its agent died"
        assert _probe_until(probe, lambda l: l.tel.v_ned is not None and np.linalg.norm(l.tel.v_ned) < 1e-3, 5), \
            f"vehicle 1 not holding: v_ned {probe.tel.v_ned}"
        p_hold = np.array(probe.tel.p_ned)
        # the others keep flying with finite setpoints
        for i in (0, 2, 3):
            st = states_after(rh, i, t_kill + 0.5, k=5)
            assert np.all(np.isfinite(st.sp_v_ned)), f"agent {i}: setpoint {st.sp_v_ned}"
            assert st.flags & S.STATE_OFFBOARD and not st.flags & S.STATE_HEARTBEAT_LOST
            assert rh.agent(i).running
        n_before = rh.last_state[0].setpoints_sent
        assert rh.wait_until(lambda: rh.last_state[0].setpoints_sent > n_before + 10, 5)
        _probe_until(probe, lambda l: False, 0.5)
        assert np.linalg.norm(np.array(probe.tel.p_ned) - p_hold) < 1e-2  # it stays where it stopped
        assert rh.core.rows[-1].n_reporting == 3

        # restart -> it rejoins
        t_restart = time.time()
        rh.agents.start(victim, wait=True, timeout=30)
        assert _probe_until(probe, lambda l: l.mode_is_offboard(), 10), "vehicle 1 not back in OFFBOARD"
        st = states_after(rh, victim, t_restart, k=10)
        assert st.flags & S.STATE_OFFBOARD and np.all(np.isfinite(st.sp_v_ned))
        assert rh.wait_until(lambda: rh.core.rows[-1].n_reporting == rh.scenario.n, 10)
    finally:
        probe.close()


def test_stale_measurements_hold_then_resume(rh):
    sitl = rh.sup.get("sitl")
    assert sitl.signal_group(signal.SIGSTOP)
    try:
        t_stop = time.time()
        # the sim clock stalls for > 1 s wall -> stale -> hold (states keep coming on the wall clock)
        ok = rh.wait_until(lambda: all(
            (st := rh.last_state.get(i)) is not None and st.t_wall > t_stop
            and st.flags & S.STATE_STALE and st.flags & S.STATE_HOLD for i in range(rh.scenario.n)), 3.0, watch=())
        flags = {i: S.STATE_FLAG_NAMES.get(rh.last_state[i].flags, rh.last_state[i].flags) for i in range(rh.scenario.n)}
        assert ok, f"not every agent held on stale measurements: {flags}"
        for i in range(rh.scenario.n):
            st = rh.last_state[i]
            assert np.all(np.nan_to_num(st.sp_v_ned) == 0.0), f"agent {i} stale but sends {st.sp_v_ned}"
    finally:
        sitl.signal_group(signal.SIGCONT)
    t_cont = time.time()
    assert rh.wait_until(lambda: all(
        (st := rh.last_state.get(i)) is not None and st.t_wall > t_cont + 0.3 and not st.flags & S.STATE_STALE
        for i in range(rh.scenario.n)), 10), "agents did not resume after the SITL came back"
    codes = [e.code for e in rh.events if e.source >= 0]
    assert S.EventCode.STALE in codes and S.EventCode.RESUMED in codes


def test_sitl_killed_agents_stop_and_report(rh):
    sitl = rh.sup.get("sitl")
    sitl.stopping = True
    t_kill = time.time()
    assert sitl.signal_group(signal.SIGKILL)
    agents = [rh.agent(i) for i in range(rh.scenario.n)]
    assert rh.wait_until(lambda: all(a.poll() is not None for a in agents), 15, watch=()), \
        "agents still running 15 s after the SITL died"
    assert [a.poll() for a in agents] == [3] * rh.scenario.n  # exit code 3: heartbeat lost
    lost = {e.source for e in rh.events if e.code == S.EventCode.HEARTBEAT_LOST and e.t_wall >= t_kill}
    assert lost == set(range(rh.scenario.n))
    for i in range(rh.scenario.n):
        assert rh.last_state[i].flags & S.STATE_HEARTBEAT_LOST
