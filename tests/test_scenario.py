"""Scenario files: every built-in loads; every kind of malformed file gives one clear line.

Through the CLI a bad file exits 2 with one line on stderr and no traceback.
"""

import subprocess
import sys

import numpy as np
import pytest

from controllers import metrics
from controllers.scenario import ScenarioError, builtin_names, load_scenario, parse_scenario

BUILTINS = ["cube8", "tetra4", "tetra4-mixed", "mixed-3b4d", "mixed-3b3d", "mixed-5b1d", "lattice100", "pyramid5"]

GOOD = """
name = "t"
[formation]
positions = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
bearing_edges = [[0, 1], [1, 2], [2, 0]]
"""


def test_builtin_list_contains_the_required_scenarios():
    assert set(BUILTINS) <= set(builtin_names())


@pytest.mark.parametrize("name", BUILTINS)
def test_every_builtin_loads_with_consistent_targets(name):
    s = load_scenario(name)
    assert s.name == name and s.description
    n = s.n
    assert s.p_target.shape == (n, 3) and s.R_target.shape == (n, 3, 3)
    np.testing.assert_allclose(np.linalg.norm(s.bearing_targets, axis=1), 1.0, atol=1e-12)
    # b* is what the metric sees at the target: zero bearing error there
    assert metrics.max_bearing_error(s.p_target, s.R_target, s.bearing_edges, s.bearing_targets) < 1e-12
    assert metrics.distance_error(s.p_target, s.distance_edges, s.distance_targets) < 1e-12
    p0, R0 = s.initial_states(2)
    assert p0.shape == (2, n, 3) and not np.allclose(p0[0], p0[1])  # runs differ
    np.testing.assert_allclose(R0 @ np.swapaxes(R0, -1, -2), np.broadcast_to(np.eye(3), R0.shape), atol=1e-12)


def test_large_builtin_has_at_least_100_agents():
    assert load_scenario("lattice100").n >= 100


def test_load_by_path(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(GOOD)
    assert load_scenario(str(f)).n == 3


BAD = {
    "wrong shape": (GOOD.replace("[0, 1, 0]]", "[0, 1]]"), "formation.positions"),
    "unknown top key": (GOOD + "\nfoo = 1\n", "foo"),
    "unknown section key": (GOOD + "\n[sim]\nduratoin = 3.0\n", "sim.duratoin"),
    "NaN": (GOOD.replace("[1, 0, 0]", "[nan, 0, 0]"), "NaN"),
    "self-loop": (GOOD.replace("[1, 2]", "[1, 1]"), "self-loop"),
    "id out of range": (GOOD.replace("[2, 0]]", "[2, 7]]"), "out of range"),
    "coincident agents": (GOOD.replace("[1, 0, 0]", "[0, 0, 0]"), "coincide"),
    "duplicate edge": (GOOD.replace("[2, 0]]", "[2, 0], [0, 1]]"), "duplicate"),
    "negative noise": (GOOD + "\n[initial]\nposition_noise = -1.0\n", "initial.position_noise"),
    "unknown law": (GOOD + '\n[control]\nlaw = "magic"\n', "control.law"),
    "not unit quaternion": (GOOD.replace("bearing_edges", "attitudes = [[1, 0, 0, 0], [2, 0, 0, 0], [1, 0, 0, 0]]\nbearing_edges"), "formation.attitudes"),
    "bad toml": ("name = \n", "TOML"),
    "missing formation": ('name = "x"\n', "[formation]"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_gives_one_line_naming_the_problem(case):
    text, needle = BAD[case]
    with pytest.raises(ScenarioError) as e:
        parse_scenario(text, "bad.toml")
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("bad.toml: ")
    assert needle in msg


@pytest.mark.parametrize("case", ["NaN", "self-loop", "unknown top key"])
def test_bad_file_through_the_cli_exits_2_with_one_line(tmp_path, case):
    f = tmp_path / "bad.toml"
    f.write_text(BAD[case][0])
    proc = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "simulate", str(f), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert str(f) in lines[0] and BAD[case][1] in lines[0]
    assert proc.stdout == ""


def test_unknown_builtin_and_missing_file_exit_2(tmp_path):
    for arg in ["no-such-scenario", str(tmp_path / "missing.toml")]:
        proc = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "simulate", arg],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_mission_section_defaults_to_the_in_air_start_and_parses():
    s = parse_scenario(GOOD)
    assert s.mission.takeoff is False and s.mission.quorum is None and s.mission.land_at_end
    m = parse_scenario(GOOD + "[mission]\ntakeoff = true\nquorum = 2\ntakeoff_altitude_m = 5.0\n"
                       "land_at_end = false\nwait_timeout_s = 30\n").mission
    assert (m.takeoff, m.quorum, m.takeoff_altitude_m, m.land_at_end, m.wait_timeout_s) == (True, 2, 5.0, False, 30.0)


@pytest.mark.parametrize("body, key", [
    ("quorum = 4", "mission.quorum"), ("quorum = 0", "mission.quorum"), ("quorum = 1.5", "mission.quorum"),
    ("takeoff = 1", "mission.takeoff"), ("takeoff_altitude_m = -2", "mission.takeoff_altitude_m"),
    ("land_timeout_s = 0", "mission.land_timeout_s"), ("loiter = 3", "mission.loiter"),
])
def test_bad_mission_keys_name_the_field(body, key):
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        parse_scenario(GOOD + "[mission]\n" + body + "\n")
