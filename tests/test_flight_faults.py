"""Faults in whole flights (swarm_bridge.flight_rehearsal): a vehicle that refuses to arm, an
autopilot killed mid-formation, one vehicle's telemetry stalled.

- Quorum (the stub SITL, its sensors and clock off, `swarm-bridge sensors` reading its MAVLink
  telemetry: the `fly` path of FlightRehearsal): vehicle 3 of tetra4 refuses to arm (`swarm-sitl
  --refuse-arm 3`). With [mission] quorum = 3 the other three take off, fly the formation, are
  measured alone (the monitor's sub-formation) and land: exit 3 (completed with faults). With the
  default quorum (all 4) the run fails at once instead of waiting: exit 1, nothing airborne left.
- Real ArduCopter (../shared/autopilots/ardupilot/arducopter or $SWARM_BRIDGE_ARDUCOPTER; skipped
  naming the missing build): one flight of tetra4, in order
  1. vehicle 1's telemetry to the ground-station sensors stalled (a TCP relay this test puts
     between the sensors and its SERIAL1, paused): it is not measured and measures nothing (the
     sensors' stale counter), its agent holds (STALE) instead of acting on old data, and resumes;
  2. vehicle 2's ArduCopter SIGKILLed: its agent reports HEARTBEAT_LOST and exits 3, it leaves
     the formation's metrics, the others converge and land; the run ends with exit 3 and no
     autopilot process left.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time

import numpy as np
import pytest
from child_procs import autopilot_pids
from waits import states_after

from controllers.geodesy import Geodetic
from swarm_bridge.autopilot_sitl import default_binary
from swarm_bridge.bus import schema as S
from swarm_bridge.commands.rehearse import exit_code
from swarm_bridge.flight_rehearsal import EXIT_DEGRADED, FlightRehearsal
from swarm_bridge.rehearsal import RehearsalConfig, RehearsalError, scenario_toml

pytestmark = pytest.mark.timeout(600)

ARDUCOPTER = default_binary("ardupilot")
need_ardupilot = pytest.mark.skipif(ARDUCOPTER is None, reason="no ArduCopter SITL build (../shared/autopilots/ardupilot/"
                                    "arducopter or $SWARM_BRIDGE_ARDUCOPTER)")
STUB_ORIGIN = Geodetic(47.397742, 8.545594, 488.0)  # swarm-sitl's default --origin


def _scenario(tmp_path, mission: str = "") -> str:
    from controllers.scenario import load_scenario

    path = tmp_path / "tetra4.toml"
    path.write_text(scenario_toml(load_scenario("tetra4")) + ("\n[mission]\n" + mission if mission else ""))
    return str(path)


# ------------------------------------------------------------------ the monitor's sub-formation

def test_monitor_judges_the_vehicles_that_fly():
    """Vehicle 3 is far off its target; excluded (failed), the rows are the sub-formation of
    0, 1, 2 at their targets: bearing error 0 to rounding. With quorum 3 the rows start without it."""
    from controllers.scenario import load_scenario
    from swarm_bridge.monitor import AgentSample, MonitorCore

    sc = load_scenario("tetra4")
    p = np.array(sc.p_target, dtype=float)
    p[3] += [3.0, -2.0, 1.0]
    R = np.asarray(sc.R_target)

    def feed(core, t, agents):
        for i in agents:
            core.on_state(AgentSample(agent=i, t_sim=t, p_ned=p[i], R_ned_body=R[i]))

    core = MonitorCore(sc, grid_dt=0.1)
    for k in range(5):
        feed(core, 0.1 * k, range(4))
    assert core.rows and core.rows[-1].bearing_error > 0.1 and core.rows[-1].worst_agent in range(4)
    assert core.exclude(3) and not core.exclude(3)
    for k in range(5, 10):
        feed(core, 0.1 * k, range(4))
    assert core.rows[-1].bearing_error < 1e-12 and core.rows[-1].n_reporting == 3
    assert core.rows[-1].worst_agent in (0, 1, 2)

    late = MonitorCore(sc, grid_dt=0.1, quorum=3)  # vehicle 3 never reports
    for k in range(5):
        feed(late, 0.1 * k, range(3))
    assert late.rows and late.rows[-1].bearing_error < 1e-12
    assert not MonitorCore(sc, grid_dt=0.1).on_state(AgentSample(agent=0, t_sim=0.0, p_ned=p[0], R_ned_body=R[0]))


# ------------------------------------------------------------------ quorum (stub)

def _stub_flight(tmp_path, mission: str, duration: float):
    from sitl.testing import SitlProcess, free_udp_base

    scen = _scenario(tmp_path, mission)
    base = free_udp_base(4)
    urls = {i: f"udpout:127.0.0.1:{base + i}" for i in range(4)}
    with SitlProcess(scen, "--base-port", str(base), "--autopilot", "ardupilot", "--airframe", "multirotor",
                     "--on-ground", "--local-frame", "home", "--refuse-arm", "3") as sp:
        cfg = RehearsalConfig(scenario=scen, airframe="multirotor", duration=duration, record=False,
                              run_dir=str(tmp_path / "run"))
        rh = FlightRehearsal(cfg, kinds=["ardupilot"] * 4, urls=urls, sensor_urls=dict(urls), origin=STUB_ORIGIN)
        error = None
        try:
            rh.start()
            rh.run()
        except RehearsalError as e:
            error = str(e)
        finally:
            rh.stop()
        assert sp.proc.poll() is None, sp.stderr_text[-2000:]
    s = rh.summary()
    if error and "error" not in s:
        s["error"] = error
    assert all(c.poll() is not None for c in rh.sup.children)
    return rh, s


def test_quorum_three_of_four_fly_without_the_one_that_refuses_to_arm(tmp_path):
    rh, s = _stub_flight(tmp_path, "quorum = 3\n", duration=25.0)
    refused = [e.text for e in rh.events if e.source == 3 and e.code == S.EventCode.FLIGHT_FAILED]
    assert refused and "arm refused" in refused[0], [e.text for e in rh.events if e.source == 3]
    assert s["flight_failed"] == [3] and s["vehicles_lost"] == [], s
    assert s["formation_vehicles"] == [0, 1, 2], s
    # judged on the three that fly: their sub-formation (6 bearing edges) converged
    assert s["converged"] and s["bearing_error"] < s["tolerance"], s
    assert s["landed_vehicles"] == [0, 1, 2] and not s["landed"], s
    assert s["on_ground"] == [0, 1, 2, 3], s  # vehicle 3 never left the ground, disarmed
    assert s["failsafe_events"] == 0, s
    assert exit_code(s) == EXIT_DEGRADED
    for i in range(3):
        phases = [e.code for e in rh.events if e.source == i and e.code == S.EventCode.PHASE_FORMATION]
        assert phases, f"agent {i} never flew the formation"


def test_default_quorum_fails_at_once_when_a_vehicle_cannot_fly(tmp_path):
    t0 = time.monotonic()
    rh, s = _stub_flight(tmp_path, "", duration=25.0)
    assert "only 3 of 4 vehicles can fly" in s.get("error", ""), s
    assert "arm refused" in s["error"], s
    assert exit_code(s) == 1
    assert time.monotonic() - t0 < rh.scenario.mission.wait_timeout_s  # it did not wait for the swarm
    assert s["on_ground"] == [0, 1, 2, 3], s  # the ones that had taken off landed on the stop path


def test_flight_exit_codes():
    from swarm_bridge.flight_rehearsal import flight_exit_code

    clean = {"n": 3, "converged": True, "landed": True, "failsafe_events": 0, "flight_failed": [], "vehicles_lost": [],
             "on_ground": [0, 1, 2], "formation_vehicles": [0, 1, 2], "dead_agents": {}}
    assert flight_exit_code(clean) == 0
    lost = dict(clean, landed=False, flight_failed=[2], vehicles_lost=[2], on_ground=[0, 1], failsafe_events=1,
                formation_vehicles=[0, 1], dead_agents={"agent2": 3})
    assert flight_exit_code(lost) == EXIT_DEGRADED  # the others converged and landed without it
    assert flight_exit_code(dict(clean, failsafe_events=1)) == EXIT_DEGRADED  # a stall that recovered
    assert flight_exit_code(dict(lost, converged=False)) == 1
    assert flight_exit_code(dict(lost, on_ground=[0])) == 1  # a survivor still in the air
    assert flight_exit_code(dict(lost, dead_agents={"agent2": 1})) == 1  # an agent crashed, its vehicle flies on
    assert flight_exit_code(dict(lost, error="sensors: exited")) == 1


# ------------------------------------------------------------------ real ArduCopter

class PausableRelay:
    """A TCP relay 127.0.0.1:port -> target that can stop delivering (paused: bytes read in
    either direction are discarded, the connections stay up: a radio link that goes silent)."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.paused = threading.Event()
        self.dropped = 0
        self._srv = socket.create_server(("127.0.0.1", 0))
        self.port = self._srv.getsockname()[1]
        self._socks: list[socket.socket] = [self._srv]
        self._closed = False
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                a, _ = self._srv.accept()
                b = socket.create_connection(self.target, timeout=5.0)
            except OSError:
                continue
            self._socks += [a, b]
            for src, dst in ((a, b), (b, a)):
                t = threading.Thread(target=self._pipe, args=(src, dst), daemon=True)
                t.start()
                self._threads.append(t)

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while not self._closed:
                data = src.recv(65536)
                if not data:
                    break
                if self.paused.is_set():
                    self.dropped += len(data)
                    continue
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self._closed = True
        for s in self._socks:
            try:
                s.close()
            except OSError:
                pass
        for t in self._threads:
            t.join(timeout=2.0)


class _RelayedFlight(FlightRehearsal):
    """The ArduCopter flight, with vehicle STALLED's sensor link through a PausableRelay."""

    STALLED = 1

    relay: PausableRelay | None = None

    def sensors_url(self, i: int) -> str:
        url = super().sensors_url(i)
        if i != self.STALLED:
            return url
        host, port = url.split(":")[1:]
        self.relay = PausableRelay((host, int(port)))
        return f"tcp:127.0.0.1:{self.relay.port}"


STALLED, KILLED = _RelayedFlight.STALLED, 2
FORMATION_S = 60.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    if ARDUCOPTER is None:
        pytest.skip("no ArduCopter SITL build (../shared/autopilots/ardupilot/arducopter or $SWARM_BRIDGE_ARDUCOPTER)")
    tmp = tmp_path_factory.mktemp("ap_faults")
    before = autopilot_pids(("arducopter",))
    cfg = RehearsalConfig(scenario="tetra4", airframe="multirotor", duration=FORMATION_S, record=False,
                          run_dir=str(tmp / "run"))
    rh = _RelayedFlight(cfg, kinds=["ardupilot"] * 4, binaries={"ardupilot": ARDUCOPTER})
    try:
        rh.start()
        assert rh.wait_until(lambda: len(rh.core.rows) >= 20, 30, watch=()), "no formation rows"
        yield rh
    finally:
        rh.stop()
        if rh.relay is not None:
            rh.relay.close()
    time.sleep(0.5)
    assert not autopilot_pids(("arducopter",)) - before, "ArduCopter processes left behind"
    assert all(c.poll() is not None for c in rh.sup.children)


def _sensor_events(rh, code, t_wall):
    return [e.text for e in rh.events if e.source == S.SOURCE_SENSORS and e.code == code and e.t_wall >= t_wall]


@need_ardupilot
def test_stalled_telemetry_holds_that_vehicle_and_recovers(flight):
    from swarm_bridge.bus import keys
    from swarm_bridge.bus.session import BusSubscriber

    rh = flight
    stale_before = rh.last_state[STALLED].stale
    cams = BusSubscriber(rh.hub, keys.all_agents(rh.run_id, "camera"), n=rh.scenario.n, pull=True)
    try:
        t_pause = time.time()
        rh.relay.paused.set()
        held = lambda: (st := rh.last_state.get(STALLED)) is not None and st.t_wall > t_pause \
            and st.flags & S.STATE_STALE and st.flags & S.STATE_HOLD  # noqa: E731
        assert rh.wait_until(held, 5.0, watch=()), "the stalled vehicle's agent did not hold"
        t_held = time.time() - t_pause
        cams.poll()  # what was measured before the stall took effect
        time.sleep(4.0)
        seen = [(msg.agent, set(msg.ids.tolist())) for msg, _ in cams.poll()]
        st = rh.last_state[STALLED]
        assert np.all(np.nan_to_num(st.sp_v_ned) == 0.0), f"a stale agent sends {st.sp_v_ned}"
        assert st.stale > stale_before
        assert seen and all(a != STALLED and STALLED not in ids for a, ids in seen), \
            "the stalled vehicle was measured, or measured others, from stale telemetry"
        for i in (0, 2, 3):
            st = states_after(rh, i, t_pause + 1.0, watch=())
            assert st.flags & S.STATE_OFFBOARD and not st.flags & (S.STATE_HOLD | S.STATE_STALE), (i, st.flags)
            assert np.all(np.isfinite(st.sp_v_ned))
        assert any(f"vehicle {STALLED}: telemetry stale" in t for t in _sensor_events(rh, S.EventCode.STALE, t_pause))
        assert rh.relay.dropped > 0
    finally:
        t_resume = time.time()
        rh.relay.paused.clear()
        cams.close()
    resumed = lambda: (st := rh.last_state.get(STALLED)) is not None and st.t_wall > t_resume + 0.2 \
        and not st.flags & (S.STATE_STALE | S.STATE_HOLD)  # noqa: E731
    assert rh.wait_until(resumed, 5.0, watch=()), "the stalled vehicle did not resume"
    print(f"\nstall: held after {t_held:.2f} s, resumed after {time.time() - t_resume:.2f} s")
    assert any(f"vehicle {STALLED}: telemetry fresh" in t for t in _sensor_events(rh, S.EventCode.RESUMED, t_resume))


@need_ardupilot
def test_killed_autopilot_the_others_fly_on(flight):
    rh = flight
    ap = rh.vehicles.fleet.children[KILLED]
    assert os.readlink(f"/proc/{ap.pid}/exe").endswith("arducopter")
    t_kill = time.time()
    os.kill(ap.pid, signal.SIGKILL)
    agent = rh.agent(KILLED)
    assert rh.wait_until(lambda: agent.poll() is not None, 10.0, watch=()), "its agent did not notice"
    print(f"\nkill: agent {KILLED} exited {agent.poll()} after {time.time() - t_kill:.2f} s")
    assert agent.poll() == 3  # heartbeat lost
    assert rh.wait_until(lambda: any(e.source == KILLED and e.code == S.EventCode.HEARTBEAT_LOST for e in rh.events)
                         and rh.core.excluded[KILLED], 5.0, watch=()), "HEARTBEAT_LOST not reported"
    for i in (0, 1, 3):
        st = states_after(rh, i, time.time(), k=5, watch=())
        assert st.flags & S.STATE_OFFBOARD and not st.flags & S.STATE_HOLD, (i, st.flags)
        assert np.all(np.isfinite(st.sp_v_ned)) and rh.agent(i).running


@need_ardupilot
def test_after_the_faults_the_others_converge_land_and_the_run_says_so(flight):
    rh = flight
    rh.run()
    rh.stop()
    s = rh.summary()
    print("\nsummary:", {k: s.get(k) for k in ("converged", "bearing_error", "time_to_converge", "flight_failed",
                                               "vehicles_lost", "landed_vehicles", "on_ground", "formation_vehicles",
                                               "failsafe_events", "measurements_dropped", "stale_ticks_by_agent",
                                               "sensors", "dead_agents", "exit_codes", "phase_times_s")})
    assert s["formation_vehicles"] == [0, 1, 3], s
    assert s["vehicles_lost"] == [KILLED] and s["flight_failed"] == [KILLED], s
    assert s["converged"] and s["bearing_error"] < s["tolerance"], s
    assert s["landed_vehicles"] == [0, 1, 3] and s["on_ground"] == [0, 1, 3] and not s["landed"], s
    assert s["dead_agents"] == {f"agent{KILLED}": 3}, s
    assert s["stale_ticks_by_agent"][STALLED] > 0, s
    assert s["sensors"]["stale"][STALLED] > 0 and s["sensors"]["stale"][KILLED] > 0, s
    assert exit_code(s) == EXIT_DEGRADED, s
