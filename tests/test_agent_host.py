"""Agents hosted together in one process compute what each would alone, from its own inputs.

One scripted world, two runs side by side on one zenoh peer (loopback): in run "alone" every
agent is a lone Agent with its own bus session and its own loop (as separate processes), in run
"hosted" the same agents share one AgentHost (one session, one subscriber per key, one loop). The
world publishes the same Clock, Cameras (with their exposure attitude) and Ranges into both runs,
from poses scripted in advance (the vehicles' fake links stand still: nothing an agent sends
changes what it measures). So each agent's camera tick k sees the same inputs in both runs: its
own Camera and Range k and its neighbours' Shares of camera k - 1 (the Shares come from the
other agents of its own run, over the bus). The setpoints must then be equal to the last bit.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from controllers import so3
from controllers.scenario import load_scenario
from swarm_bridge.agent import Agent, AgentOptions
from swarm_bridge.agent.fake_link import PerfectLink
from swarm_bridge.agent.host import AgentHost, host_exit_code
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import Camera, Clock, Range

CAMERA_HZ = 10.0  # 5 control slots per camera period: the Shares of k - 1 are drained before tick k


class ScriptedWorld:
    """Poses p(k) = p0 + (p* - p0) min(1, k / 40), R(k) = R0 exp(hat(0.01 k e_z)) at frame k
    (10 Hz, real time); each frame: Clock (unless `clock` is False: a field bus, wall time), then
    every agent's Camera and Range, into every run."""

    def __init__(self, sc, runs: list[str], clock: bool = True) -> None:
        from swarm_bridge.bus.session import declare_publisher, free_tcp_endpoint, open_session

        self.sc, self.runs, self.clock = sc, runs, clock
        self.endpoint = free_tcp_endpoint()
        self.session = open_session(mode="peer", listen=[self.endpoint])
        self.p0, self.R0 = sc.initial_state(0)
        self.pub = {run: (declare_publisher(self.session, keys.clock(run)),
                          [declare_publisher(self.session, keys.camera(run, i)) for i in range(sc.n)],
                          [declare_publisher(self.session, keys.range_(run, i)) for i in range(sc.n)]) for run in runs}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def pose(self, k: int):
        a = min(1.0, k / 40.0)
        p = self.p0 + (self.sc.p_target - self.p0) * a
        R = self.R0 @ so3.exp(np.array([0.0, 0.0, 0.01 * k]))
        return p, R

    def _run(self) -> None:
        n = self.sc.n
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            k += 1
            t = k / CAMERA_HZ
            p, R = self.pose(k)
            q = so3.matrix_to_quat_wxyz(R)
            msgs = []
            for i in range(n):
                ids = np.array([j for j in range(n) if j != i], dtype=np.int64)
                u = p[i] - p[ids]
                r = np.linalg.norm(u, axis=1)
                b = (u / r[:, None]) @ R[i]  # b_ij = R_i^T (p_i - p_j) / r_ij [body of i]
                msgs.append((Camera(agent=i, seq=k, t_sim=t, t_wall_pub=0.0, ids=ids, b_body=b,
                                    std_rad=np.zeros(len(ids)), q_ned_body=q[i] / np.linalg.norm(q[i])),
                             Range(agent=i, seq=k, t_sim=t, t_wall_pub=0.0, ids=ids, r_m=r, std_m=np.zeros(len(ids)))))
            for run in self.runs:
                clock, cams, rngs = self.pub[run]
                if self.clock:
                    clock.put(Clock(seq=k, t_sim=t, t_wall=time.time(), speedup=1.0).encode())
                for i, (cam, rng) in enumerate(msgs):
                    rngs[i].put(rng.encode())
                    cam.t_wall_pub = time.time()
                    cams[i].put(cam.encode())
            self._stop.wait(max(0.0, t0 + k / CAMERA_HZ - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.session.close()


def _record_camera_ticks(agent: Agent, out: dict) -> None:
    """Wrap the agent's core: the setpoint of the first tick on each camera message, keyed by
    its inputs: (camera seq, ((j, camera stamp of j's Share), ...)). A stalled process can tick
    before a neighbour's newest Share arrived: that tick had other inputs and is keyed apart."""
    tick = agent.core.tick
    seen = set()

    def recording(R_i, p_ned, camera, rng, shares, stale=False):
        res = tick(R_i, p_ned, camera, rng, shares, stale)
        if camera is not None and camera.seq not in seen and not stale:
            seen.add(camera.seq)
            assert camera.agent == agent.i and (rng is None or rng.agent == agent.i)
            assert set(shares) <= set(agent.core.tab.neighbours)
            assert all(e.j == j for j, e in shares.items())
            s = res.setpoint
            key = (camera.seq, tuple(sorted((j, e.t_meas) for j, e in shares.items())))
            out[key] = np.concatenate([s.v_ned, s.w_body if s.w_body is not None else [s.yaw_rate]])
        return res

    agent.core.tick = recording


def _opts(sc, i, world, run):
    return AgentOptions(scenario=sc, agent_id=i, mavlink_url="fake:", zenoh_connect=[world.endpoint], run_id=run,
                        arm=True, hold_before_mode_s=0.2, hold_min_messages=3, connect_timeout_s=20.0)


@pytest.mark.timeout(90)
def test_hosted_agents_produce_the_setpoints_they_produce_alone():
    sc = load_scenario("tetra4")
    tag = time.monotonic_ns() % 10**9
    run_alone, run_hosted = f"alone{tag}", f"hosted{tag}"
    world = ScriptedWorld(sc, [run_alone, run_hosted])
    still = lambda: 0.0  # noqa: E731  the fake vehicles stand still: the world is scripted
    alone = [Agent(_opts(sc, i, world, run_alone), link=PerfectLink(world.p0[i], world.R0[i], clock=still, system=i + 1))
             for i in range(sc.n)]
    host = AgentHost([_opts(sc, i, world, run_hosted) for i in range(sc.n)], zenoh_connect=[world.endpoint],
                     links={i: PerfectLink(world.p0[i], world.R0[i], clock=still, system=i + 1) for i in range(sc.n)})
    got_alone = {i: {} for i in range(sc.n)}
    got_hosted = {i: {} for i in range(sc.n)}
    for a in alone:
        _record_camera_ticks(a, got_alone[a.i])
    for a in host.agents:
        _record_camera_ticks(a, got_hosted[a.i])
    codes_alone: dict[int, int] = {}
    codes_hosted: dict[int, int] = {}

    def lone(a):
        with a:
            codes_alone[a.i] = a.run()

    def hosted():
        with host:
            codes_hosted.update(host.run())

    threads = [threading.Thread(target=lone, args=(a,), daemon=True) for a in alone]
    threads.append(threading.Thread(target=hosted, daemon=True))
    try:
        for t in threads:
            t.start()
        time.sleep(0.5)  # every session open and subscribed before the first frame
        world.start()
        deadline = time.monotonic() + 30
        while not all(a.ready for a in alone + host.agents):
            assert time.monotonic() < deadline, "agents not ready"
            time.sleep(0.05)
        t_end = time.monotonic() + 6.0  # 60 frames in control
        while time.monotonic() < t_end:
            time.sleep(0.1)
    finally:
        host.request_stop()
        for a in alone:
            a.request_stop()
        for t in threads:
            t.join(10)
        world.close()
    assert codes_alone == {i: 0 for i in range(sc.n)} and codes_hosted == {i: 0 for i in range(sc.n)}
    assert host_exit_code(codes_hosted) == 0
    compared = 0
    for i in range(sc.n):
        # camera ticks on the same inputs in both runs (most of them: a tick differs only when a
        # process was stalled past a Share's arrival), every neighbour's Share among them; half
        # of the ~60 frames in control, so a loaded machine stalling a run for 2-3 s still passes
        common = sorted(k for k in set(got_alone[i]) & set(got_hosted[i]) if len(k[1]) == len(alone[i].core.tab.neighbours))
        assert len(common) >= 30, (i, len(common), len(got_alone[i]), len(got_hosted[i]))
        for k in common:
            assert np.array_equal(got_alone[i][k], got_hosted[i][k]), (i, k, got_alone[i][k], got_hosted[i][k])
            compared += 1
        moving = np.array([np.linalg.norm(got_alone[i][k][:3]) for k in common])
        assert np.all(moving > 1e-3)  # the law is working on these inputs (not held setpoints)
    assert compared >= 30 * sc.n


@pytest.mark.timeout(120)
def test_agent_cli_hosts_several_agents_against_the_sitl(tmp_path):
    """`swarm-bridge agent --ids 0-3` as one process against swarm-sitl (its own sensors on the
    bus), every agent over mutual TLS with the host's credentials: all four reach OFFBOARD and
    armed, the formation's bearing error falls, SIGTERM ends the process with code 0 and every
    agent's STOPPED event."""
    import os
    import signal
    import subprocess
    import sys

    from sitl.testing import SitlProcess, free_udp_base
    from swarm_bridge.bus import security
    from swarm_bridge.bus.schema import STATE_ARMED, STATE_OFFBOARD, Event, EventCode, State
    from swarm_bridge.bus.session import BusSubscriber, free_tcp_endpoint, open_session

    n = 4
    run_id = f"h{os.getpid()}"
    role = security.host_role(range(n))
    creds = security.RunCredentials.make(tmp_path / "bus", run_id, security.roles(n) + [role])
    ep = "tls" + free_tcp_endpoint()[3:]
    hub = open_session(mode="router", listen=[ep], overrides=security.router_overrides(creds))
    states: dict[int, list[State]] = {i: [] for i in range(n)}
    events: list[Event] = []
    subs = [BusSubscriber(hub, keys.all_agents(run_id, "state"), lambda m, k: states[m.agent].append(m)),
            BusSubscriber(hub, keys.all_agents(run_id, "event"), lambda m, k: events.append(m))]
    base = free_udp_base(n)
    env = dict(os.environ, HOME=str(tmp_path))
    sensors_cfg = security.write_client_config(creds, security.SENSORS, tmp_path / "sensors.json5", connect=[ep])
    host_cfg = security.write_client_config(creds, role, tmp_path / "host.json5", connect=[ep])
    sitl = SitlProcess("tetra4", "--base-port", str(base), "--speedup", "1", "--zenoh-config", str(sensors_cfg),
                       "--run-id", run_id, env=env)
    log_path = tmp_path / "host.log"
    proc = None
    try:
        sitl.__enter__()
        with open(log_path, "w") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "swarm_bridge.cli", "agent", "--scenario", "tetra4", "--ids", f"0-{n - 1}",
                 *(a for i in range(n) for a in ("--mavlink", f"udpout:127.0.0.1:{base + i}")),
                 "--zenoh-config", str(host_cfg), "--run-id", run_id, "--arm"],
                stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        text = log_path.read_text
        deadline = time.monotonic() + 60
        while not all(f"agent {i}: ready" in text() for i in range(n)):
            assert proc.poll() is None and time.monotonic() < deadline, text()
            time.sleep(0.1)
        deadline = time.monotonic() + 10
        while not all(s and s[-1].flags & STATE_OFFBOARD and s[-1].flags & STATE_ARMED for s in states.values()):
            assert time.monotonic() < deadline, [hex(s[-1].flags) if s else None for s in states.values()]
            time.sleep(0.05)
        err0 = max(s[-1].max_bearing_error for s in states.values())
        t0 = min(s[-1].t_sim for s in states.values())
        while min(s[-1].t_sim for s in states.values()) < t0 + 4.0:
            assert time.monotonic() < deadline + 20, "4 s of sim time"
            time.sleep(0.1)
        err1 = max(s[-1].max_bearing_error for s in states.values())
        assert err1 < 0.75 * err0, (err0, err1)
        assert all(s[-1].rejected == 0 for s in states.values())
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0, text()
        time.sleep(0.3)
        assert {e.source for e in events if e.code == EventCode.STOPPED} == set(range(n))
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        sitl.stop()
        for s in subs:
            s.close()
        hub.close()


def test_a_host_session_takes_the_zenoh_id_given():
    """`--zenoh-id` (what a router's per-peer QoS rules name: the rehearsal's hub batches
    towards each host) is the id of the host's one session, which all its agents use."""
    from swarm_bridge.bus.session import make_zid

    sc = load_scenario("tetra4")
    run = f"zid{time.monotonic_ns() % 10**9}"
    world = ScriptedWorld(sc, [run])
    zid = make_zid()
    host = AgentHost([_opts(sc, i, world, run) for i in range(2)], zenoh_connect=[world.endpoint], zenoh_id=zid,
                     links={i: PerfectLink(world.p0[i], world.R0[i], clock=lambda: 0.0, system=i + 1) for i in range(2)})
    try:
        with host:
            assert str(host.session.info.zid()) == zid
            assert all(a.bus.session is host.session for a in host.agents)
    finally:
        world.close()


@pytest.mark.timeout(200)
def test_rehearse_hosts_agents_per_process_and_converges(tmp_path):
    """`swarm-bridge rehearse tetra4 --agents-per-process 2` (mutual TLS, the hosts' own
    certificates): two agent processes of two agents each, the formation converges, every
    agent's setpoints count, nothing rejected, no failsafe."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, HOME=str(tmp_path))
    run_dir = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "rehearse", "tetra4", "--agents-per-process", "2",
                        "--until-converged", "1", "--duration", "60", "--no-record", "--json", "--quiet",
                        "--run-dir", str(run_dir)], capture_output=True, text=True, env=env, timeout=180)
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert p.returncode == 0, (s.get("error"), p.stderr[-2000:])
    assert s["converged"] and s["ended_converged"]
    assert s["payloads_rejected"] == 0 and s["failsafe_events"] == 0 and not s.get("dead_agents")
    logs = sorted(f.name for f in run_dir.glob("agent*.log"))
    assert logs == ["agents0-1.log", "agents2-3.log"], logs
    for name in logs:
        text = (run_dir / name).read_text()
        a, b = (int(x) for x in name[6:-4].split("-"))
        assert all(f"swarm-bridge agent {i}: ready" in text for i in (a, b)), text[-2000:]


@pytest.mark.parametrize("args,needle", [
    (["--ids", "0-2", "--mavlink", "udpout:127.0.0.1:9"], "--mavlink: given 1 times for 3"),
    (["--ids", "2-1", "--mavlink", "udpout:127.0.0.1:9"], "--ids"),
    (["--ids", "0,0", "--mavlink", "udpout:127.0.0.1:9", "--mavlink", "udpout:127.0.0.1:9"], "--ids"),
    (["--ids", "7-8", "--mavlink", "udpout:127.0.0.1:9", "--mavlink", "udpout:127.0.0.1:9"], "--ids 8"),
    (["--ids", "0-1", "--id", "0", "--mavlink", "udpout:127.0.0.1:9"], "--id"),
    (["--ids", "0-1", "--mavlink", "udpout:127.0.0.1:9", "--mavlink", "/dev/ttyNOPE"], "--mavlink /dev/ttyNOPE"),
])
def test_agent_host_cli_bad_input_one_line_exit_2(args, needle, capsys, tmp_path, monkeypatch):
    from swarm_bridge.cli import main

    monkeypatch.setenv("HOME", str(tmp_path))
    assert main(["agent", "--scenario", "cube8", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm-bridge agent: error:") and needle in err and len(err.splitlines()) == 1, err


def test_auto_agents_per_process():
    from swarm_bridge.agent_hosts import AUTO_ALONE_MAX, agent_groups, auto_k, child_name

    assert auto_k(8, 2) == 1 and auto_k(AUTO_ALONE_MAX, 2) == 1
    assert auto_k(100, 2) == 25 and auto_k(100, 8) == 7
    groups = agent_groups(10, 4)
    assert groups == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    assert [child_name(g) for g in agent_groups(5, 4)] == ["agents0-3", "agent4"]


def _stall_collections(monkeypatch, hold_s: float) -> list[float]:
    """Every gc.collect() holds the GIL for hold_s first (a PyDLL call keeps it), as a full
    collection of a big process on a loaded machine does. -> the monotonic times of the calls."""
    import ctypes
    import gc

    stalls: list[float] = []
    collect = gc.collect

    def collect_holding_the_gil(*args):
        stalls.append(time.monotonic())
        ctypes.PyDLL(None).usleep(int(hold_s * 1e6))
        return collect(*args)

    monkeypatch.setattr(gc, "collect", collect_holding_the_gil)
    return stalls


def _run_in_control(world, runner, agents, run, hold_s: float) -> dict:
    """`with runner: run()` in a thread; the world starts once the sessions are up, and the
    run is stopped hold_s after every agent is in control. -> what run() returned."""
    codes: dict = {}

    def body():
        with runner:
            codes.update(run())

    t = threading.Thread(target=body, daemon=True)
    try:
        t.start()
        time.sleep(0.5)
        world.start()
        deadline = time.monotonic() + 30
        while not all(a.ready for a in agents):
            assert time.monotonic() < deadline and t.is_alive(), "agents not ready"
            time.sleep(0.05)
        time.sleep(hold_s)
    finally:
        runner.request_stop()
        t.join(10)
        world.close()
    return codes


@pytest.mark.timeout(60)
@pytest.mark.parametrize("clock", [True, False], ids=["sim-clock", "wall-clock"])
def test_a_long_collection_at_loop_entry_is_not_a_stale_failsafe(monkeypatch, clock):
    """The collection before the control loop holds the GIL (here 0.6 s, twice the staleness
    bound of 0.3 s, which leaves the 10 Hz world 0.2 s of jitter): the camera callbacks queued
    meanwhile have not run when the loop starts. The agent must let them in before its first
    tick, so no tick is stale and no STALE edge is raised; the world kept publishing throughout."""
    import dataclasses

    sc = load_scenario("tetra4")
    run = f"gcstall{time.monotonic_ns() % 10**9}"
    world = ScriptedWorld(sc, [run], clock=clock)
    opts = dataclasses.replace(_opts(sc, 0, world, run), stale_after_s=0.3)
    agent = Agent(opts, link=PerfectLink(world.p0[0], world.R0[0], clock=lambda: 0.0, system=1))
    assert agent.inbox.stale_after == 0.3
    stalls = _stall_collections(monkeypatch, 0.6)
    codes = _run_in_control(world, agent, [agent], lambda: {0: agent.run()}, 1.0)
    assert stalls and codes == {0: 0}
    assert agent.stale_ticks == 0, agent.stale_ticks


@pytest.mark.timeout(60)
def test_a_host_collects_once_at_loop_entry_so_agents_in_control_do_not_stall(monkeypatch):
    """Each hosted agent reaching its control loop would collect and freeze the process's objects,
    holding the GIL (here 0.6 s, twice the staleness bound): every agent already in control
    would stall each time, long enough to go stale. The host collects for the first one only."""
    import dataclasses

    sc = load_scenario("tetra4")
    run = f"gconce{time.monotonic_ns() % 10**9}"
    world = ScriptedWorld(sc, [run])
    host = AgentHost([dataclasses.replace(_opts(sc, i, world, run), stale_after_s=0.3) for i in range(sc.n)],
                     zenoh_connect=[world.endpoint],
                     links={i: PerfectLink(world.p0[i], world.R0[i], clock=lambda: 0.0, system=i + 1) for i in range(sc.n)})
    stalls = _stall_collections(monkeypatch, 0.6)
    codes = _run_in_control(world, host, host.agents, host.run, 1.5)
    assert codes == {i: 0 for i in range(sc.n)}
    assert len(stalls) == 1
    assert [a.stale_ticks for a in host.agents] == [0] * sc.n


def test_waker_writes_one_byte_per_wait_and_never_loses_a_wake():
    """A host's 25 camera callbacks per exposure each call `Waker.set()`: only the first since
    the last `clear()` writes to the pipe (a syscall, and a GIL release and re-acquire in zenoh's
    thread); every set after a clear makes the next select() return."""
    import os
    import select

    from swarm_bridge.agent.controller import Waker

    w = Waker()
    try:
        for _ in range(25):
            w.set()
        assert os.read(w.r, 4096) == b"x"  # one byte for 25 wakes
        w.set()  # pending: it was never cleared, so no second byte
        with pytest.raises(BlockingIOError):
            os.read(w.r, 4096)
        w.clear()
        for _ in range(3):
            w.set()
            assert select.select([w.fileno()], [], [], 0.0)[0] == [w.fileno()]
            w.clear()
            assert select.select([w.fileno()], [], [], 0.0)[0] == []
    finally:
        w.close()
