"""Whole agents in one test process: the real Agent (bus port, inbox, pacer, lifecycle, reports)
on perfect-tracking fake links, with a real zenoh peer on loopback playing the world.

The world (`FakeWorld`) holds every vehicle's PerfectLink on one sim clock and publishes, from
their poses, what the SITL's sensors would: each agent's Camera and Range (noise-free, 30 Hz sim)
and the Clock (10 Hz sim). The agents connect to it as zenoh clients, exactly as in a rehearsal.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from controllers import metrics
from controllers.scenario import load_scenario
from swarm_bridge.agent import Agent, AgentOptions
from swarm_bridge.agent.fake_link import PerfectLink
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import Camera, Clock, Range, State

SPEEDUP = 2.0  # sim s per wall s: the Clock says so and the agents pace their slots on it


class FakeWorld:
    """n PerfectLinks on sim time t = SPEEDUP * (wall since start), and a zenoh peer publishing
    their sensors. `links[i]` goes to agent i; `states` collects the agents' States by id."""

    def __init__(self, sc, run_id: str, camera_hz: float = 30.0, clock_hz: float = 10.0) -> None:
        from swarm_bridge.bus.session import BusSubscriber, declare_publisher, free_tcp_endpoint, open_session

        self.sc, self.run = sc, run_id
        self.t0 = time.monotonic()
        self.endpoint = free_tcp_endpoint()
        self.session = open_session(mode="peer", listen=[self.endpoint])
        p0, R0 = sc.initial_state(0)
        self.links = [PerfectLink(p0[i], R0[i], clock=self.t_sim, system=i + 1) for i in range(sc.n)]
        self.pub_clock = declare_publisher(self.session, keys.clock(run_id))
        self.pub_cam = [declare_publisher(self.session, keys.camera(run_id, i)) for i in range(sc.n)]
        self.pub_rng = [declare_publisher(self.session, keys.range_(run_id, i)) for i in range(sc.n)]
        self.states: dict[int, list[State]] = {i: [] for i in range(sc.n)}
        self._lock = threading.Lock()
        self.sub = BusSubscriber(self.session, keys.all_agents(run_id, "state"), self._on_state, expect=State)
        self.camera_dt, self.clock_dt = 1.0 / camera_hz, 1.0 / clock_hz
        self.be = sc.bearing_edges.astype(int)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def t_sim(self) -> float:
        return SPEEDUP * (time.monotonic() - self.t0)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        got = [link.state() for link in self.links]
        return np.array([p for p, _ in got]), np.array([R for _, R in got])

    def bearing_error(self) -> float:
        p, R = self.poses()
        return float(metrics.max_bearing_error(p, R, self.be, self.sc.bearing_targets))

    def _on_state(self, msg: State, key: str) -> None:
        with self._lock:
            self.states[msg.agent].append(msg)

    def _run(self) -> None:
        k_cam = k_clock = 0
        while not self._stop.is_set():
            t = self.t_sim()
            if t >= k_clock * self.clock_dt:
                k_clock += 1
                self.pub_clock.put(Clock(seq=k_clock, t_sim=t, t_wall=time.time(), speedup=SPEEDUP).encode())
            if t >= k_cam * self.camera_dt:
                k_cam += 1
                p, R = self.poses()
                for i in range(self.sc.n):
                    ids = np.array([j for j in range(self.sc.n) if j != i], dtype=np.int64)
                    u = p[i] - p[ids]
                    r = np.linalg.norm(u, axis=1)
                    b = (u / r[:, None]) @ R[i]  # b_ij = R_i^T (p_i - p_j) / r_ij [body of i]
                    now = time.time()
                    self.pub_cam[i].put(Camera(agent=i, seq=k_cam, t_sim=t, t_wall_pub=now, ids=ids, b_body=b,
                                               std_rad=np.zeros(len(ids))).encode())
                    self.pub_rng[i].put(Range(agent=i, seq=k_cam, t_sim=t, t_wall_pub=now, ids=ids, r_m=r,
                                              std_m=np.zeros(len(ids))).encode())
            t_next = min(k_cam * self.camera_dt, k_clock * self.clock_dt)
            self._stop.wait(max(0.0, (t_next - self.t_sim()) / SPEEDUP))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sub.close()
        self.session.close()


def _opts(sc, i, world, run_id):
    return AgentOptions(scenario=sc, agent_id=i, mavlink_url="fake:", zenoh_connect=[world.endpoint], run_id=run_id,
                        arm=True, hold_before_mode_s=0.2, hold_min_messages=3, connect_timeout_s=20.0)


def _run_lone(agent: Agent, codes: dict) -> None:
    with agent:
        codes[agent.i] = agent.run()


@pytest.mark.timeout(90)
def test_whole_agents_on_perfect_links_converge_over_the_bus():
    """Four lone agents (each its own bus session and loop, as separate processes would be) on
    perfect-tracking links: every one reaches its control loop, streams setpoints at the loop
    rate in sim time, and the formation converges: its bearing error falls below the scenario's
    tolerance (tetra4 is infinitesimally rigid, so the bearing-only law converges exponentially;
    perfect tracking adds no lag)."""
    sc = load_scenario("tetra4")
    run_id = f"whole{time.monotonic_ns() % 10**9}"
    world = FakeWorld(sc, run_id)
    agents = [Agent(_opts(sc, i, world, run_id), link=world.links[i]) for i in range(sc.n)]
    codes: dict[int, int] = {}
    threads = [threading.Thread(target=_run_lone, args=(a, codes), daemon=True) for a in agents]
    try:
        e0 = world.bearing_error()
        assert e0 > 100 * sc.sim.tolerance
        for t in threads:
            t.start()
        deadline = time.monotonic() + 30
        while not all(a.ready for a in agents):
            assert time.monotonic() < deadline, f"agents not ready: {[a.i for a in agents if not a.ready]}"
            assert all(t.is_alive() for t in threads), f"an agent ended early: {codes}"
            time.sleep(0.05)
        t_ready = world.t_sim()
        sent0 = [link.sent for link in world.links]
        deadline = time.monotonic() + 40
        while world.bearing_error() > sc.sim.tolerance:
            assert time.monotonic() < deadline, f"bearing error {world.bearing_error():.3g} from {e0:.3g}"
            time.sleep(0.1)
        rate = [(link.sent - s0) / (world.t_sim() - t_ready) for link, s0 in zip(world.links, sent0)]
        # 50 Hz slots in sim time, at most one tick each; a slot missed under load is filled later
        assert all(40.0 < r < 52.0 for r in rate), rate
        assert all(world.states[i] for i in range(sc.n))
        st = world.states[0][-1]
        assert st.setpoints_sent > 0 and st.rejected == 0
        assert all(link.offboard and link.armed for link in world.links)  # the lifecycle's mode and arming
    finally:
        for a in agents:
            a.request_stop()
        for t in threads:
            t.join(10)
        world.close()
    assert codes == {i: 0 for i in range(sc.n)}
    assert all(not t.is_alive() for t in threads)
