"""`swarm-bridge rehearse` argument handling (no processes started) and the scenario override file."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.scenario import load_scenario
from swarm_bridge.cli import main as cli_main
from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig, dump_toml, scenario_toml
from swarm_bridge.rehearsal_params import vehicle_params


@pytest.mark.parametrize("argv, needle", [
    (["rehearse", "no-such-scenario", "--no-record"], "no such built-in scenario"),
    (["rehearse", "cube8", "--speedup", "0", "--no-record"], "--speedup"),
    (["rehearse", "cube8", "--duration", "-1", "--no-record"], "--duration"),
    (["rehearse", "cube8", "--rrd", "/nonexistent-dir/x.rrd"], "--rrd"),
    (["rehearse", "cube8", "--run-id", "a/b", "--no-record"], "--run-id"),
    (["rehearse", "cube8", "--control-hz", "0", "--no-record"], "--control-hz"),
    (["rehearse", "cube8", "--camera-hz", "inf", "--no-record"], "--camera-hz"),
    (["rehearse", "cube8", "--camera-hz", "-5", "--no-record"], "--camera-hz"),
])
def test_user_errors_exit_2_with_one_line(argv, needle, capsys, tmp_path):
    code = cli_main(argv + ["--run-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and needle in err[0] and err[0].startswith("swarm-bridge rehearse: error:")


@pytest.mark.parametrize("argv, needle", [
    (["rehearse", "--autopilot", "inav"], "--autopilot"),
    (["rehearse", "--speedup", "fast"], "--speedup"),
    (["rehearse", "--control-hz", "fast"], "--control-hz"),
    (["rehearse", "--bogus"], "--bogus"),
])
def test_bad_flags_are_one_line_exit_2(argv, needle, capsys):
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_law_override_writes_an_equivalent_scenario(tmp_path):
    rh = Rehearsal(RehearsalConfig("cube8", law="gradient", record=False, run_dir=str(tmp_path)))
    path = rh.scenario_arg
    assert path.endswith(".toml") and path.startswith(str(tmp_path))
    a, b = load_scenario("cube8"), load_scenario(path)
    assert b.control.law == "gradient" and a.control.law == "bearing_only"
    for f in ("p_target", "R_target", "bearing_edges", "distance_edges"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert (a.sensors, a.safety, a.sim, a.initial_seed, a.initial_scale) == (b.sensors, b.safety, b.sim, b.initial_seed, b.initial_scale)
    np.testing.assert_array_equal(a.initial_state()[0], b.initial_state()[0])
    # without an override the children get the name itself
    assert Rehearsal(RehearsalConfig("cube8", record=False, run_dir=str(tmp_path))).scenario_arg == "cube8"


def test_rate_overrides_reach_the_children_and_the_summary(tmp_path):
    rh = Rehearsal(RehearsalConfig("lattice100", control_hz=40.0, camera_hz=12.5, law="gradient", record=False,
                                   run_dir=str(tmp_path)))
    a, b = load_scenario("lattice100"), load_scenario(rh.scenario_arg)
    assert (b.control.rate_hz, b.sensors.rate_hz, b.control.law) == (40.0, 12.5, "gradient")
    assert (rh.scenario.control.rate_hz, rh.scenario.sensors.rate_hz) == (40.0, 12.5)
    # nothing else moved: the other rates and the rest of both tables
    assert (b.control.share_rate_hz, b.control.state_rate_hz) == (a.control.share_rate_hz, a.control.state_rate_hz)
    assert b.sensors.stagger == a.sensors.stagger and b.sensors.latency_s == a.sensors.latency_s
    np.testing.assert_array_equal(a.bearing_edges, b.bearing_edges)
    # the agents and the SITL are given the override file, not the built-in name
    rh.args.hub_endpoint = "tcp/127.0.0.1:7447"
    assert rh.scenario_arg in rh.args.agent(0, lambda i: f"udpout:127.0.0.1:{14540 + i}")
    assert rh.scenario_arg in rh.args.sitl(14540)


def test_dump_toml_roundtrips_every_value_kind(tmp_path):
    import tomllib

    doc = {"name": "x", "description": "a \"quoted\" text", "formation": {"positions": [[0.0, 1.5, -2.0], [1e-3, 2, 3]]},
           "sensors": {"max_range_m": float("inf"), "rate_hz": 30}, "flags": {"on": True}}
    assert tomllib.loads(dump_toml(doc)) == doc
    assert "formation" in tomllib.loads(scenario_toml(load_scenario("cube8")))


@pytest.mark.parametrize("autopilot, airframe, speedup, want", [
    ("px4", "rigid-body", 1.0, {}),
    ("px4", "rigid-body", 2.0, {}),
    ("px4", "rigid-body", 5.0, {"COM_OF_LOSS_T": 2.5}),  # 0.5 s of wall time, as at speedup 2
    ("ardupilot", "rigid-body", 1.0, {"WP_YAW_BEHAVIOR": 0.0}),  # heading follows the body rates
    ("ardupilot", "multirotor", 5.0, {}),  # multirotor mode sends yaw rate itself
])
def test_vehicle_params_before_flight(autopilot, airframe, speedup, want, tmp_path):
    rh = Rehearsal(RehearsalConfig("tetra4", autopilot=autopilot, airframe=airframe, speedup=speedup,
                                   record=False, run_dir=str(tmp_path)))
    assert vehicle_params(rh.cfg) == want


@pytest.mark.parametrize("argv, want", [
    (["lattice100"], "auto"),  # the default: hosted above 16 vehicles
    (["cube8"], 1),
    (["lattice100", "--agents-per-process", "1"], 1),
    (["lattice100", "--agents-per-process", "10"], 10),
    (["lattice100", "--sitl-binary", "/nonexistent/arducopter"], 1),  # a whole flight: one per process
    (["MISSION"], 1),
])
def test_agents_per_process_defaults_to_auto_and_one_for_a_flight(argv, want, tmp_path):
    import os

    from swarm_bridge.agent_hosts import auto_k
    from swarm_bridge.commands.rehearse import _resolve_k, build_parser

    mission = tmp_path / "lattice-mission.toml"
    mission.write_text(scenario_toml(load_scenario("lattice100")) + "\n[mission]\ntakeoff = true\n")
    args = build_parser().parse_args([str(mission) if a == "MISSION" else a for a in argv])
    cores = len(os.sched_getaffinity(0))
    assert _resolve_k(args) == (auto_k(100, cores) if want == "auto" else want)
    if want == "auto":
        assert _resolve_k(args) > 1
