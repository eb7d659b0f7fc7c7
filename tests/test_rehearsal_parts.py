"""The rehearsal's pure parts, without a process: the children's command lines (ChildArgs), how a
flight went (FlightStatus, flight_exit_code), and the size of the rehearsal's classes."""

from __future__ import annotations

import importlib
import inspect

import pytest

from controllers.geodesy import Geodetic
from controllers.scenario import load_scenario
from swarm_bridge.bus import schema as S
from swarm_bridge.flight_rehearsal import EXIT_DEGRADED, flight_exit_code
from swarm_bridge.flight_status import FlightStatus, phase_times
from swarm_bridge.rehearsal import RehearsalConfig
from swarm_bridge.rehearsal_argv import ChildArgs, origin_text, stub_url

ORIGIN = Geodetic(47.397742, 8.545594, 488.0)


def _args(tmp_path, **cfg) -> ChildArgs:
    c = RehearsalConfig("tetra4", bus_auth="none", run_dir=str(tmp_path), **cfg)
    a = ChildArgs(c, load_scenario("tetra4"), "tetra4", "run1", tmp_path)
    a.hub_endpoint = "tcp/127.0.0.1:7447"
    return a


def _flag(argv: list[str], name: str) -> list[str]:
    """The values following each occurrence of `name`."""
    return [argv[k + 1] for k, a in enumerate(argv) if a == name]


def test_agent_argv_alone_and_hosted(tmp_path):
    a = _args(tmp_path)
    argv = a.agent(2, lambda j: stub_url(14000, j))
    assert _flag(argv, "--id") == ["2"] and _flag(argv, "--mavlink") == ["udpout:127.0.0.1:14002"]
    assert _flag(argv, "--zenoh-connect") == ["tcp/127.0.0.1:7447"] and _flag(argv, "--run-id") == ["run1"]
    assert "--zenoh-config" not in argv  # an open bus: no client config file
    hosted = _args(tmp_path, agents_per_process=2)
    argv = hosted.agent(3, lambda j: stub_url(14000, j))
    assert _flag(argv, "--ids") == ["2-3"]
    assert _flag(argv, "--mavlink") == ["udpout:127.0.0.1:14002", "udpout:127.0.0.1:14003"]
    # the cameras of the vehicles one process hosts share a shutter (one wake-up per exposure)
    assert _flag(hosted.sitl(15000), "--camera-group") == ["2"] and "--camera-group" not in a.sitl(15000)


def test_flight_argv_carry_the_origin(tmp_path):
    a = _args(tmp_path, airframe="multirotor")
    o = origin_text(ORIGIN)
    agent = a.flight_agent(1, "udpout:127.0.0.1:14541", ORIGIN)
    assert "--flight" in agent and f"--origin={o}" in agent and "--arm" not in agent
    sitl = a.sitl(15000, on_ground_about=ORIGIN)
    assert {"--on-ground", "--no-sensors", "--no-clock", f"--origin={o}"} <= set(sitl)
    assert _flag(sitl, "--local-frame") == ["home"] and "--on-ground" not in a.sitl(15000)
    urls = [f"udpout:127.0.0.1:{15000 + i}" for i in range(4)]
    sensors = a.sensors(urls, ORIGIN, prefix=["sensors-cmd"])
    assert sensors[:2] == ["sensors-cmd", "tetra4"]
    assert _flag(sensors, "--vehicle") == [f"{i}={u}" for i, u in enumerate(urls)]
    assert "--rt-priority" not in sensors + agent


def test_flight_rt_priority_reaches_the_ground_sensors_and_the_agents(tmp_path):
    """The ground sensors are a flight's camera source: the SITL's stage of the ladder."""
    a = _args(tmp_path, airframe="multirotor", rt_priority=10)
    sensors = a.sensors(["udpout:127.0.0.1:15000"] * 4, ORIGIN, prefix=["sensors-cmd"])
    assert _flag(sensors, "--rt-priority") == ["10"]
    assert _flag(a.flight_agent(1, "udpout:127.0.0.1:14541", ORIGIN), "--rt-priority") == ["12"]


def _state(i: int, flags: int, stale: int = 0) -> S.State:
    return S.State(agent=i, flags=flags, stale=stale)


def test_flight_status_per_vehicle():
    events = [S.Event(source=3, t_sim=0.0, code=S.EventCode.FLIGHT_FAILED, text="arm refused", t_wall=1.0),
              S.Event(source=0, t_sim=0.0, code=S.EventCode.PHASE_PREFLIGHT, t_wall=10.0),
              S.Event(source=0, t_sim=0.0, code=S.EventCode.PHASE_ARM, t_wall=12.5),
              S.Event(source=1, t_sim=0.0, code=S.EventCode.PHASE_PREFLIGHT, t_wall=10.0),
              S.Event(source=1, t_sim=0.0, code=S.EventCode.PHASE_ARM, t_wall=11.0),
              S.Event(source=1, t_sim=0.0, code=S.EventCode.PHASE_TAKEOFF, t_wall=14.0)]
    last = {0: _state(0, S.STATE_LANDED), 1: _state(1, S.STATE_LANDED | S.STATE_ARMED),
            2: _state(2, S.STATE_HEARTBEAT_LOST, stale=4), 3: _state(3, 0)}
    lost_process = {1}
    st = FlightStatus(4, events, last, lambda: set(lost_process))
    assert st.failed() == {1, 2, 3}
    assert st.vehicles_lost() == [1, 2]
    assert st.failure_text(3) == "vehicle 3: arm refused" and st.failure_text(0) == "vehicle 0"
    assert st.landed_vehicles() == [0] and st.on_ground() == [0, 3]
    assert phase_times(events) == {"preflight": 2.5, "arm": 3.0}
    with pytest.raises(Exception, match="only 1 of 4 vehicles can fly"):
        st.check_quorum(3)
    lost_process.clear()
    st.check_quorum(2)  # 2 of 4 can fly


def test_flight_exit_codes_from_the_summary():
    clean = {"n": 3, "converged": True, "landed": True, "failsafe_events": 0, "flight_failed": [],
             "vehicles_lost": [], "on_ground": [0, 1, 2], "formation_vehicles": [0, 1, 2], "dead_agents": {}}
    assert flight_exit_code(clean) == 0
    faulty = dict(clean, landed=False, flight_failed=[2], vehicles_lost=[2], on_ground=[0, 1],
                  formation_vehicles=[0, 1], dead_agents={"agent2": 3})
    assert flight_exit_code(faulty) == EXIT_DEGRADED
    assert flight_exit_code(dict(faulty, converged=False)) == 1


MAX_METHODS = 20
PARTS = ["swarm_bridge.rehearsal", "swarm_bridge.flight_rehearsal", "swarm_bridge.rehearsal_argv",
         "swarm_bridge.rehearsal_hub", "swarm_bridge.rehearsal_monitoring", "swarm_bridge.rehearsal_agents",
         "swarm_bridge.flight_vehicles", "swarm_bridge.flight_status"]


@pytest.mark.parametrize("module", PARTS)
def test_no_class_of_the_rehearsal_has_more_than_20_methods(module):
    """Methods (functions and properties) per class, over its project bases too."""
    mod = importlib.import_module(module)
    for cls in (c for c in vars(mod).values() if inspect.isclass(c) and c.__module__ == module):
        names = {k for b in cls.__mro__ if b.__module__.split(".")[0] in ("swarm_bridge", "sitl", "controllers")
                 for k, v in vars(b).items() if inspect.isfunction(v) or isinstance(v, (property, staticmethod,
                                                                                        classmethod))}
        assert len(names) <= MAX_METHODS, f"{module}.{cls.__name__}: {len(names)} methods"


def test_hosts_get_zenoh_ids_the_hub_batches_towards(tmp_path):
    """Each process hosting several agents gets a zenoh id of its own (`--zenoh-id`), and the
    hub's rule batching towards them names exactly those ids and keeps the publishers' DROP;
    a lone agent gets none, and `hosts_batched=False` turns it off."""
    from swarm_bridge.bus.session import batch_towards

    hosted = _args(tmp_path, agents_per_process=2)
    url = lambda j: stub_url(14000, j)  # noqa: E731
    zids = [_flag(hosted.agent(i, url), "--zenoh-id") for i in (0, 2)]
    assert zids == [[hosted.host_zids[0]], [hosted.host_zids[2]]] and zids[0] != zids[1]
    assert "--zenoh-id" not in _args(tmp_path).agent(0, url)
    assert "--zenoh-id" not in _args(tmp_path, agents_per_process=2, hosts_batched=False).agent(0, url)
    hosts, recorder = batch_towards(list(hosted.host_zids.values()), block=False), batch_towards(["ab"])
    assert hosts[0]["zids"] == list(hosted.host_zids.values())
    assert hosts[0]["overwrite"] == {"express": False}  # congestion control: the publisher's
    assert recorder[0]["overwrite"] == {"express": False, "congestion_control": "block"}
