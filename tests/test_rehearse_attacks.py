"""Attacks on a running rehearsal from another process's position on the same machine.

1. Defaults (mutual TLS + access control): a client without credentials cannot connect; a
   client holding agent 1's credentials floods the bus with everything it must not publish
   (eight forged States of a converged formation, agent 2's Shares, Cameras of agents 0 and 1,
   a Clock a day ahead, Metrics claiming convergence). The router drops all of it: the swarm
   converges on its own, the hub and the recorder see only the real agents' States, and review
   of the recording agrees with rehearse.
2. An open bus (`bus_auth="none"`, what an attacker with sensors credentials could also do):
   one Clock and one State at +1e5 s. Each consumer drops them as time jumps (counted): no
   agent freezes, the monitor emits one row per grid step and no more, the recorder's clock
   stays on the swarm's, and the run ends on time, converged for real.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from controllers.scenario import load_scenario
from swarm_bridge.bus import keys, security
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.session import BusError, open_session
from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig

FORGED_SEQ = 10**9
CLI = [sys.executable, "-m", "swarm_bridge.cli"]


def _env(tmp_path):
    env = dict(os.environ)
    env["HOME"] = str(tmp_path)
    return env


def _forged_state(i, p, q, t):
    z = np.zeros(3)
    return S.State(agent=i, seq=FORGED_SEQ, t_sim=t, t_wall=time.time(), t_meas=t, p_ned=np.asarray(p, float),
                   q_ned_body=np.asarray(q, float), v_body_cmd=z, w_body_cmd=z, sp_v_ned=z, sp_yaw_rate=0.0,
                   sp_body_rates=z, max_bearing_error=0.0, flight_mode="OFFBOARD",
                   flags=S.STATE_OFFBOARD | S.STATE_ARMED).encode()


def _flood(session, run, scn, t_now, stop: threading.Event, sent: list[int]):
    """Everything agent 1 must not publish, every 20 ms, until stop."""
    n = scn.n
    q_t = _target_quats(scn)
    p_fake = np.asarray(scn.p_target, float) * 3.0  # a 'converged' formation somewhere else
    unit = np.array([[1.0, 0.0, 0.0]])
    while not stop.is_set():
        t = t_now()
        for i in range(n):
            if i != 1:
                session.put(keys.state(run, i), _forged_state(i, p_fake[i], q_t[i], t))
        session.put(keys.share(run, 2), S.Share(agent=2, seq=FORGED_SEQ, t_sim=t, t_meas=t,
                                                q_ned_body=np.array([1.0, 0, 0, 0]), ids=np.array([3]),
                                                flags=np.array([1]), b_body=unit, r_m=np.array([1.0]),
                                                bstar_body=unit, dstar_m=np.array([np.nan])).encode())
        for i in (0, 1):
            session.put(keys.camera(run, i), S.Camera(agent=i, seq=FORGED_SEQ, t_sim=t, t_wall_pub=time.time(),
                                                      ids=np.array([(i + 1) % n]), b_body=unit,
                                                      std_rad=np.array([0.0])).encode())
        session.put(keys.clock(run), S.Clock(seq=FORGED_SEQ, t_sim=t + 1e5, t_wall=time.time(), speedup=1.0).encode())
        session.put(keys.metrics(run), S.Metrics(t_sim=t, bearing_error=0.0, distance_error=0.0, cost=0.0,
                                                 shape_error=0.0, scale=1.0, centroid=np.zeros(3), n_reporting=n,
                                                 seq=FORGED_SEQ).encode())
        sent[0] += n + 4
        stop.wait(0.02)


def _target_quats(scn):
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(np.asarray(scn.R_target)).as_quat()
    return xyzw[:, [3, 0, 1, 2]]


def test_defaults_refuse_strangers_and_drop_another_agents_forgeries(tmp_path):
    scn = load_scenario("cube8")
    rrd = tmp_path / "attacked.rrd"
    cfg = RehearsalConfig("cube8", speedup=1.0, duration=14.0, rrd=str(rrd), run_dir=str(tmp_path / "run"))
    stop = threading.Event()
    sent = [0]
    with Rehearsal(cfg) as rh:
        assert rh.cfg.bus_auth == "mtls" and rh.hub_endpoint.startswith("tls/")
        port = rh.hub_endpoint.rsplit(":", 1)[1]
        # strangers: plain tcp, TLS without a client certificate
        with pytest.raises(BusError):
            open_session("client", connect=[f"tcp/127.0.0.1:{port}"]).close()
        with pytest.raises(BusError):
            open_session("client", connect=[rh.hub_endpoint], overrides={
                "transport/link/tls/root_ca_certificate": str(rh.creds.ca_path)}).close()
        # an insider with agent 1's certificate
        mallory = open_session("client", connect=[rh.hub_endpoint],
                               overrides=security.client_overrides(rh.creds, "agent-1"))
        flood = threading.Thread(target=_flood, args=(mallory, rh.run_id, scn,
                                                      lambda: max(rh.monitor.t_sim_clock, 0.0), stop, sent), daemon=True)
        flood.start()
        try:
            rh.run()
        finally:
            stop.set()
            flood.join(5)
            mallory.close()
    s = rh.summary()
    assert sent[0] > 1000  # the attack ran throughout
    assert "error" not in s, s.get("error")
    assert s["converged"] and s["bearing_error"] < scn.sim.tolerance
    # only the real agents' States reached the hub and the recorder (no forged sequence number)
    assert s["states_published"] < FORGED_SEQ
    assert s["states_published"] == s["states_received"] == s["recorder_state_received"]
    assert s["time_jumps"] == 0  # the future Clock never arrived anywhere
    assert s["payloads_rejected"] == 0  # nor anything else the agents would have had to reject
    assert s["recorder_metrics_logged"] == s["metrics_published"]  # no forged Metrics recorded
    assert not s["dead_agents"]
    rv = subprocess.run(CLI + ["review", str(rrd), "--json"], capture_output=True, text=True, timeout=120,
                        env=_env(tmp_path))
    assert rv.returncode == 0, rv.stderr[-2000:]
    review = json.loads(rv.stdout.strip().splitlines()[-1])
    for key in ("converged", "bearing_error", "shape_error", "steps"):
        assert review[key] == s[key], key


def test_open_bus_future_clock_and_state_are_events_not_loops(tmp_path):
    duration = 12.0
    cfg = RehearsalConfig("tetra4", speedup=1.0, duration=duration, bus_auth="none",
                          rrd=str(tmp_path / "open.rrd"), run_dir=str(tmp_path / "run"))
    with Rehearsal(cfg) as rh:
        assert rh.hub_endpoint.startswith("tcp/")
        assert rh.wait_until(lambda: len(rh.core.rows) > 10, 60), "no metrics rows"
        stranger = open_session("client", connect=[rh.hub_endpoint])  # an open bus takes anyone
        try:
            t = rh.core.rows[-1].t_sim
            stranger.put(keys.clock(rh.run_id), S.Clock(seq=1, t_sim=t + 1e5, t_wall=time.time(), speedup=1.0).encode())
            st = rh.last_state[2]
            stranger.put(keys.state(rh.run_id, 2), _forged_state(2, st.p_ned, st.q_ned_body, t + 1e5))
            t0 = time.monotonic()
            rh.run()
            wall = time.monotonic() - t0
        finally:
            stranger.close()
    s = rh.summary()
    assert "error" not in s, s.get("error")
    assert wall < duration + 30.0  # not hung in the monitor's emit path
    assert s["converged"], "agents froze on the future Clock"
    assert s["time_jumps"] >= 2  # the hub's Clock and the monitor's State, both dropped
    assert s["payloads_rejected"] >= 4  # and every agent dropped the Clock (counted in its State)
    assert s["metrics_published"] <= duration / cfg.grid_dt + 40  # one row per grid step, not 1e6
    assert s["sim_duration"] == pytest.approx(duration, abs=0.2)
    rec = _recorder_summary(rh)
    assert rec["t_sim_last"] < 1e4 and rec["time_jumps"] >= 1  # the recorder's clock stayed on the swarm's
    assert rec["logged"]["state"] == rec["received"]["state"]  # the forged State is still on record


def _recorder_summary(rh) -> dict:
    text = rh.sup.get("recorder").log_path.read_text()
    line = [ln for ln in text.splitlines() if ln.startswith('{"recorder_summary"')][-1]
    return json.loads(line)["recorder_summary"]


def test_dead_agent_is_reported_and_fails_the_run(tmp_path, capsys):
    import signal

    from swarm_bridge.commands.rehearse import exit_code, print_summary

    cfg = RehearsalConfig("tetra4", speedup=1.0, duration=8.0, record=False, run_dir=str(tmp_path / "run"))
    with Rehearsal(cfg) as rh:
        assert rh.wait_until(lambda: len(rh.core.rows) > 5, 60), "no metrics rows"
        assert rh.agent(2).signal_group(signal.SIGKILL)  # nobody asked it to stop
        rh.run()
    s = rh.summary()
    assert s["dead_agents"] == {"agent2": -signal.SIGKILL}
    err = capsys.readouterr().err
    assert "agent2 exited unexpectedly" in err  # said even without a live table (--quiet)
    assert exit_code(s) == 1  # converged or not: a controller died
    assert exit_code({**s, "agent_loss_allowed": True}) == (0 if s["converged"] else 1)
    import io

    buf = io.StringIO()
    print_summary(s, buf)
    assert "dead_agents" in buf.getvalue() and "agent2 (exit -9)" in buf.getvalue()


def test_rehearse_zenoh_config_with_only_auth_still_flies(tmp_path):
    """A user config with an auth section and no mode: the hub runs it as router, the children
    as clients (explicitly), with the default mTLS on top; data flows and the swarm converges."""
    f = tmp_path / "auth-only.json5"
    f.write_text('{ transport: { auth: { usrpwd: { user: "ops", password: "secret" } } } }')
    (tmp_path / "users.txt").write_text("ops:secret\n")
    full = tmp_path / "auth-full.json5"  # what --bus-auth none needs: the router's dictionary too
    full.write_text('{ transport: { auth: { usrpwd: { user: "ops", password: "secret", dictionary_file: "%s" } } } }'
                    % (tmp_path / "users.txt"))
    p = subprocess.run(CLI + ["rehearse", "tetra4", "--bus-auth", "none", "--zenoh-config", str(f),
                              "--run-dir", str(tmp_path / "refused")], capture_output=True, text=True, timeout=60,
                       env=_env(tmp_path))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "dictionary_file" in p.stderr, p.stderr
    for conf, extra in ((f, ()), (full, ("--bus-auth", "none"))):
        p = subprocess.run(CLI + ["rehearse", "tetra4", "--duration", "6", "--speedup", "2", "--no-record", "--quiet",
                                  "--json", "--zenoh-config", str(conf), "--run-dir", str(tmp_path / f"run{len(extra)}"),
                                  *extra], capture_output=True, text=True, timeout=240, env=_env(tmp_path))
        s = json.loads(p.stdout.strip().splitlines()[-1])
        assert s["steps"] > 20 and s["states_received"] > 100, (extra, p.stderr[-2000:])
        assert p.returncode == (0 if s["converged"] else 1)
        mode = json.loads(open(tmp_path / f"run{len(extra)}" / "bus" / "agent-0.json5").read())["mode"]
        assert mode == "client"


def test_rehearse_bad_zenoh_config_is_one_line_and_starts_nothing(tmp_path):
    f = tmp_path / "bad.json5"
    f.write_text("{ mode: 'router', transport: { nonsense: 1 } ")
    p = subprocess.run(CLI + ["rehearse", "tetra4", "--zenoh-config", str(f), "--run-dir", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=60, env=_env(tmp_path))
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and "bad.json5" in p.stderr
    assert not (tmp_path / "run" / "agent0.log").exists()


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _hub_endpoint_of(pid: int, timeout: float = 90.0) -> str | None:
    """The --zenoh-connect endpoint on the command line of one of `pid`'s children."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for c in _children(pid):
            try:
                argv = open(f"/proc/{c}/cmdline", "rb").read().split(b"\0")
            except OSError:
                continue
            if b"--zenoh-connect" in argv:
                return argv[argv.index(b"--zenoh-connect") + 1].decode()
        time.sleep(0.2)
    return None


def test_sigterm_stops_rehearse_under_a_future_clock_flood(tmp_path):
    """An open bus flooded with Clocks at +1e5 s (faster than the SITL's own): rehearse keeps
    pumping (no unbounded loop anywhere) and SIGTERM stops it, children and all, with a summary."""
    import signal

    run_dir = tmp_path / "run"
    p = subprocess.Popen(CLI + ["rehearse", "tetra4", "--bus-auth", "none", "--duration", "600", "--no-record",
                                "--quiet", "--json", "--run-dir", str(run_dir), "--run-id", "flood"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(tmp_path))
    try:
        ep = _hub_endpoint_of(p.pid)
        assert ep is not None, "no child with --zenoh-connect"
        deadline = time.monotonic() + 90
        while not (run_dir / "sitl.log").exists() or "ready" not in (run_dir / "sitl.log").read_text():
            assert time.monotonic() < deadline, "SITL not ready"
            time.sleep(0.2)
        time.sleep(3.0)  # flying
        stranger = open_session("client", connect=[ep])
        try:
            t_end = time.monotonic() + 4.0
            k = 0
            while time.monotonic() < t_end:
                k += 1
                stranger.put(keys.clock("flood"), S.Clock(seq=k, t_sim=1e5 + 0.01 * k, t_wall=time.time(),
                                                          speedup=1.0).encode())
                time.sleep(0.01)
            t_sig = time.monotonic()
            p.send_signal(signal.SIGTERM)
            out, err = p.communicate(timeout=60)
            stop_s = time.monotonic() - t_sig
        finally:
            stranger.close()
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert stop_s < 40, f"rehearse took {stop_s:.0f} s to stop"
    s = json.loads(out.strip().splitlines()[-1])
    assert s["interrupted"] and s["metrics_published"] < 600 / 0.1  # bounded, whatever the clocks said
    left = []
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = open(f"/proc/{d}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"--run-id" in argv and argv[argv.index(b"--run-id") + 1:][:1] == [b"flood"]:
            left.append(int(d))
    assert not left, f"children left running: {left}"
