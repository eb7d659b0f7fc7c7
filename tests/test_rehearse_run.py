"""End-to-end rehearsals as processes: `swarm-bridge rehearse ... --json` (hub, SITL, one agent
process per vehicle, recorder), compared with `simulate` on the same scenario and law.

Kept to three short runs (the suite runs on 2 cores): cube8 with the recorder (PX4, rigid body),
tetra4-mixed with ArduPilot (scale recovered within 1 %), pyramid5 in multirotor mode against the
multirotor airframe (R^3 x S^1). Durations are sim seconds after every agent reports.

Why the rehearsal differs from `simulate` (dt 5 ms, exact measurements at every step): the agents
run the law at 50 Hz on camera bearings sampled at 30 Hz and delivered over zenoh with ms latency,
send velocity setpoints the SITL holds for a whole control period, and start their control loops
up to ~1 s apart (each arms on its own). Convergence stays exponential with the same rate to
first order (the sample-and-hold step 20 ms is far below the time constant, seconds), so the
time to converge after the start agrees to within a fraction, and the final errors agree to
within the time skew of the starts (a factor of a few on a 1e-4 level).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from child_procs import communicate_and_stop

from controllers.scenario import load_scenario
from controllers.simulator import simulate_scenario

CLI = [sys.executable, "-c", "import sys; from swarm_bridge.cli import main; sys.exit(main(sys.argv[1:]))"]


def _env(tmp_path):
    env = dict(os.environ)
    env["HOME"] = str(tmp_path / "home")  # rerun writes analytics state under HOME
    (tmp_path / "home").mkdir(exist_ok=True)
    return env


def _rehearse(tmp_path, *args, timeout=150):
    """Run the CLI; -> (exit code, summary dict from the last stdout line, stderr text)."""
    proc = subprocess.Popen(CLI + ["rehearse", *args, "--json", "--run-dir", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(tmp_path),
                            start_new_session=True)
    out, err = communicate_and_stop(proc, timeout, grace_s=30)
    lines = out.strip().splitlines()
    assert lines, f"no stdout; stderr:\n{err[-3000:]}"
    return proc.returncode, json.loads(lines[-1]), err


SIMULATE_KEYS = ("converged", "time_to_converge", "bearing_error", "distance_error", "cost", "shape_error",
                 "scale_initial", "scale_final", "centroid_drift", "steps", "wall_time_s")
LINK_KEYS = ("setpoints_sent", "measurements_dropped", "payloads_rejected", "failsafe_events",
             "latency_p50_ms", "latency_p99_ms")


def test_cube8_rehearsal_converges_like_simulate_and_review_agrees(tmp_path):
    rrd = tmp_path / "cube8.rrd"
    code, s, err = _rehearse(tmp_path, "cube8", "--speedup", "1", "--duration", "14", "--rrd", str(rrd))
    assert code == 0, f"exit {code}: {s.get('error')}\n{err[-3000:]}"
    for k in SIMULATE_KEYS + LINK_KEYS:
        assert k in s, k
    scn = load_scenario("cube8")
    assert s["converged"] and s["bearing_error"] < scn.sim.tolerance
    assert s["setpoints_sent"] > 8 * 50 * 10  # 8 agents, ~50 Hz, >= 10 s
    assert s["payloads_rejected"] == 0
    # failsafes (a stale-measurement hold when the loaded machine stalls a process) are counted, not forbidden
    assert s["failsafe_events"] == sum(s["failsafe_by_agent"])
    assert 0 < s["latency_p50_ms"] <= s["latency_p99_ms"]
    assert set(s["exit_codes"].values()) == {0}  # everyone stopped cleanly (agents held first)
    assert 0.5 < s["sitl_effective_speedup"] <= 1.01  # the SITL's own --stats: sim s per wall s

    # simulate, same law, per-agent saturation (each agent limits its own speed, as the agents do)
    sim = simulate_scenario(scn, saturation="per_agent", duration=30.0)
    ss = sim.summary()
    ttc_rh = s["time_to_converge"] - s["t_control_start"]
    assert ss["converged"]
    assert abs(ttc_rh - ss["time_to_converge"]) <= 0.25 * ss["time_to_converge"] + 0.5, (ttc_rh, ss["time_to_converge"])
    # final errors against simulate's at the same time after the start
    k = int(np.searchsorted(sim.times, s["sim_duration"]))
    for key, series in (("bearing_error", sim.bearing_error[0]), ("shape_error", sim.shape_error[0])):
        ratio = s[key] / series[k]
        assert 0.1 < ratio < 10, (key, s[key], series[k])
    # the formation keeps its scale and barely drifts, as the bearing-only law implies
    assert s["scale_final"] == pytest.approx(s["scale_initial"], rel=0.02)
    assert s["centroid_drift"] < 0.2

    # the recorder logged everything it received, and review reads the same summary back
    assert s["recorder_received"] == s["recorder_logged"] and s["recorder_lost"] == 0
    assert s["recorder_metrics_logged"] == s["metrics_published"] == s["steps"] + 1
    # every State the agents published (by their sequence numbers) reached the hub and the recorder,
    # and the recorder logged every one
    assert s["states_published"] == s["states_received"] == s["recorder_state_received"] == s["recorder_state_logged"]
    rv = subprocess.run(CLI + ["review", str(rrd), "--json"], capture_output=True, text=True, timeout=60,
                        env=_env(tmp_path))
    assert rv.returncode == 0, rv.stderr[-2000:]
    review = json.loads(rv.stdout.strip().splitlines()[-1])
    for key in ("converged", "time_to_converge", "bearing_error", "distance_error", "shape_error", "cost",
                "scale_initial", "scale_final", "centroid_drift", "steps"):
        assert review[key] == s[key], key


def test_tetra4_mixed_ardupilot_recovers_the_target_scale(tmp_path):
    code, s, err = _rehearse(tmp_path, "tetra4-mixed", "--autopilot", "ardupilot", "--speedup", "2",
                             "--duration", "40", "--no-record")
    assert "error" not in s, f"{s.get('error')}\n{err[-3000:]}"
    scn = load_scenario("tetra4-mixed")
    scale_target = float(np.sqrt(np.mean(np.sum((scn.p_target - scn.p_target.mean(0)) ** 2, axis=1))))
    assert s["scale_initial"] > 1.15 * scale_target  # it starts 1.3x too large ...
    assert abs(s["scale_final"] / scale_target - 1) < 0.01, (s["scale_final"], scale_target)  # ... and recovers
    assert s["shape_error"] < 0.01 and s["distance_error"] < 0.05
    assert s["autopilot"] == "ardupilot" and s["setpoints_sent"] > 4 * 50 * 15
    # simulate (same law) gets there too (within 1 % from ~31 s on)
    sim = simulate_scenario(scn, saturation="per_agent", duration=s["sim_duration"])
    assert abs(sim.scale[0, -1] / scale_target - 1) < 0.015
    # exit code: 0 only if converged (bearing error below the tolerance)
    assert code == (0 if s["converged"] else 1)


def test_multirotor_mode_converges_in_r3s1(tmp_path):
    code, s, err = _rehearse(tmp_path, "pyramid5", "--airframe", "multirotor", "--speedup", "1",
                             "--duration", "14", "--no-record")
    assert code == 0, f"exit {code}: {s.get('error')}\n{err[-3000:]}"
    assert s["airframe"] == "multirotor" and s["metrics_mode"] == "r3s1"
    assert s["converged"] and s["shape_error"] < 1e-2
    scn = load_scenario("pyramid5")
    ss = simulate_scenario(scn, saturation="per_agent", mode="r3s1", duration=30.0).summary()
    ttc_rh = s["time_to_converge"] - s["t_control_start"]
    # slower than the kinematic simulation: the multirotor's 0.3 s velocity lag
    assert ss["time_to_converge"] * 0.75 - 0.5 <= ttc_rh <= 2.0 * ss["time_to_converge"] + 1.0, (ttc_rh, ss["time_to_converge"])


def test_until_converged_ends_the_run_once_the_formation_held(tmp_path):
    hold = 2.0
    code, s, err = _rehearse(tmp_path, "tetra4", "--until-converged", str(hold), "--duration", "120", "--no-record")
    assert code == 0, f"exit {code}: {s.get('error')}\n{err[-3000:]}"
    assert s["ended_converged"] is True and s["converged"]
    # the streak starts at or after the first converged row, so the end is at least `hold` after it,
    # and far before the cap
    t_end = s["t_control_start"] + s["sim_duration"]
    assert t_end >= s["time_to_converge"] + hold - 1e-6, (s["time_to_converge"], t_end)
    assert s["sim_duration"] < 120 - 10
    # steady-state latency is reported apart from the start-up transient
    assert 0 < s["latency_steady_p50_ms"] <= s["latency_steady_p99_ms"]
    assert s["latency_startup_p99_ms"] is None or s["latency_startup_p99_ms"] > 0


def _procs_with(token: str) -> list[int]:
    """PIDs of live processes whose command line contains `token` (our run dir)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
            with open(f"/proc/{d}/stat") as f:
                zombie = f.read().split(")")[-1].split()[0] == "Z"
        except OSError:
            continue
        if token in cmd and not zombie:
            out.append(int(d))
    return out


def test_sigterm_mid_run_stops_everything_and_still_reports(tmp_path):
    import signal
    import time

    rrd = tmp_path / "t.rrd"
    run_dir = tmp_path / "run"
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err_f:
        run_id = f"sigterm-{os.getpid()}-{time.monotonic_ns() % 10**9}"
        proc = subprocess.Popen(CLI + ["rehearse", "tetra4", "--duration", "600", "--json", "--rrd", str(rrd),
                                       "--run-dir", str(run_dir), "--run-id", run_id],
                                stdout=subprocess.PIPE, stderr=err_f, text=True, env=_env(tmp_path),
                                start_new_session=True)
        try:
            deadline = time.monotonic() + 60
            while "max bearing err" not in err_path.read_text():  # the live table shows metrics rows
                assert proc.poll() is None, err_path.read_text()[-3000:]
                assert time.monotonic() < deadline, err_path.read_text()[-3000:]
                time.sleep(0.2)
            assert len(_procs_with(run_id)) == 1 + 1 + 4 + 1  # rehearse, sitl, 4 agents, recorder
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:  # the test failed early: the rehearsal's own stop path first
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(10)
            for pid in _procs_with(run_id):  # belt and braces: our children, by their unique run id
                os.kill(pid, signal.SIGKILL)
    s = json.loads(out.strip().splitlines()[-1])
    assert s["interrupted"] is True and s["steps"] >= 1
    assert proc.returncode == (0 if s["converged"] else 1)
    # the stop path: agents first (hold, exit 0), then the SITL, then the recorder; nothing left running
    assert set(s["exit_codes"].values()) == {0}, s["exit_codes"]
    assert _procs_with(run_id) == []
    assert s["recorder_received"] == s["recorder_logged"]
    verify = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=60, env=_env(tmp_path))
    assert verify.returncode == 0, verify.stderr[-2000:]


def test_children_stop_themselves_when_the_rehearsal_is_killed(tmp_path):
    """SIGKILL of the rehearsal skips its stop path; each child notices its parent is gone and
    runs its own clean stop (agents hold and exit, the SITL and the recorder close)."""
    import signal
    import time

    run_id = f"orphan-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err_f:
        proc = subprocess.Popen(CLI + ["rehearse", "tetra4", "--duration", "600", "--no-record", "--run-dir",
                                       str(tmp_path / "run"), "--run-id", run_id],
                                stdout=subprocess.DEVNULL, stderr=err_f, env=_env(tmp_path), start_new_session=True)
        try:
            deadline = time.monotonic() + 60
            while len(_procs_with(run_id)) < 1 + 1 + 4:  # rehearse, sitl, 4 agents
                assert proc.poll() is None and time.monotonic() < deadline, err_path.read_text()[-3000:]
                time.sleep(0.2)
            proc.kill()
            proc.wait(10)
            deadline = time.monotonic() + 15
            while _procs_with(run_id) and time.monotonic() < deadline:
                time.sleep(0.2)
            assert _procs_with(run_id) == [], "children outlived the killed rehearsal"
        finally:
            for pid in _procs_with(run_id):
                os.kill(pid, signal.SIGKILL)
    logs = {p.name: p.read_text() for p in (tmp_path / "run").glob("agent*.log")}
    assert len(logs) == 4 and all("stopped" in t for t in logs.values()), logs  # clean agent exits
