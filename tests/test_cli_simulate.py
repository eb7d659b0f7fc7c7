"""`swarm-bridge simulate` and `swarm-bridge rigidity` as processes: output contracts, plots."""

import json
import subprocess
import sys

import pytest

from controllers import metrics
from controllers.scenario import load_scenario

KEYS = set(metrics.SUMMARY_KEYS) | {"wall_time_s"}


def _run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "swarm_bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_simulate_json_is_the_last_line_with_every_key():
    proc = _run("simulate", "cube8", "--duration", "3", "--dt", "0.01", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert KEYS <= set(out)
    assert out["steps"] == 300 and out["scenario"] == "cube8" and out["runs"] == 1
    assert isinstance(out["converged"], bool)
    assert out["scale_initial"] > 0 and out["centroid_drift"] < 1e-9


def test_simulate_many_runs_reports_per_run_arrays_and_fraction():
    proc = _run("simulate", "cube8", "--law", "bearing_only", "--duration", "15", "--dt", "0.02", "--runs", "4",
                "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert KEYS <= set(out) and out["runs"] == 4
    assert out["fraction_converged"] == 1.0 and out["converged"] is True
    assert all(len(out["per_run"][k]) == 4 for k in metrics.SUMMARY_KEYS)
    assert len(set(out["per_run"]["scale_initial"])) == 4  # four different starts


def test_simulate_not_converged_still_exits_0_and_says_so():
    proc = _run("simulate", "cube8", "--law", "paper_literal", "--duration", "5", "--dt", "0.02", "--json")
    assert proc.returncode == 0
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["converged"] is False and out["time_to_converge"] is None


def test_simulate_human_summary_and_plot(tmp_path):
    png = tmp_path / "fig.png"
    proc = _run("simulate", "tetra4-mixed", "--duration", "4", "--dt", "0.02", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    assert "converged:" in proc.stdout and "scale (Eq. 19)" in proc.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_simulate_r3s1_mode():
    proc = _run("simulate", "pyramid5", "--mode", "r3s1", "--duration", "3", "--dt", "0.02", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["mode"] == "r3s1"


@pytest.mark.parametrize("flags", [["--runs", "0"], ["--dt", "-1"], ["--duration", "nan"], ["--law", "magic"]])
def test_simulate_bad_flags_exit_2_without_traceback(flags):
    proc = _run("simulate", "cube8", *flags)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and proc.stderr.strip()


def test_rigidity_json_cube8_is_rigid():
    proc = _run("rigidity", "cube8", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {"n", "setting", "rank", "required_rank", "infinitesimally_rigid", "flexible_motions"} <= set(out)
    assert (out["n"], out["setting"], out["rank"], out["required_rank"]) == (8, "se3", 41, 41)
    assert out["infinitesimally_rigid"] is True and out["flexible_motions"] == []


def test_rigidity_json_cube_without_diagonals_is_flexible(tmp_path):
    s = load_scenario("cube8")
    diagonals = {(0, 7), (1, 6), (2, 5), (3, 4)}
    edges = [[int(i), int(j)] for i, j in s.bearing_edges if (min(i, j), max(i, j)) not in diagonals]
    assert len(edges) == 24
    f = tmp_path / "cube24.toml"
    f.write_text(f'name = "cube24"\n[formation]\npositions = {s.p_target.tolist()}\nbearing_edges = {edges}\n')
    proc = _run("rigidity", str(f), "--json", "--minimal")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (out["rank"], out["required_rank"], out["infinitesimally_rigid"]) == (39, 41, False)
    assert len(out["flexible_motions"]) == 2
    assert "minimal_bearing_edges" in out and len(out["minimal_bearing_edges"]) <= 24


@pytest.mark.parametrize("name,rank", [("mixed-3b4d", 10), ("mixed-3b3d", 9), ("mixed-5b1d", 11), ("tetra4-mixed", 18)])
def test_rigidity_of_the_mixed_builtins_matches_the_theory_note(name, rank):
    out = json.loads(_run("rigidity", name, "--json").stdout.strip().splitlines()[-1])
    assert (out["rank"], out["required_rank"]) == (rank, 18)


def test_rigidity_r3s1_setting_on_pyramid5():
    out = json.loads(_run("rigidity", "pyramid5", "--setting", "r3s1", "--json").stdout.strip().splitlines()[-1])
    assert (out["setting"], out["rank"], out["required_rank"], out["infinitesimally_rigid"]) == ("r3s1", 15, 15, True)


def test_simulate_rrd_writes_a_recording(tmp_path):
    import os

    rrd = tmp_path / "sim.rrd"
    env = dict(os.environ, HOME=str(tmp_path))  # rerun writes under HOME
    proc = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "simulate", "cube8", "--duration", "2",
                           "--dt", "0.02", "--rrd", str(rrd), "--json"], capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["rrd"] == str(rrd)
    assert rrd.stat().st_size > 1000
