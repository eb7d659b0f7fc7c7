"""The monitor as a bus node and the off-loop bus puts, with a real zenoh router on loopback.

- ReliableSender: put() returns while the publisher's put is blocked (the caller's loop never
  waits), sends everything in order once it unblocks, counts what a full queue dropped.
- BusMonitor: States from client sessions become Metrics on sb/<run>/metrics, exactly the rows
  its MonitorCore computed; an agent's liveliness token that disappears is
  reported (agents_lost, a PEER_LOST Event); reporting gaps come from n_reporting.
- BusMonitor and the rehearsal's monitor share their handling of States, Events and Clocks
  (`MonitorInputs`): one forged Clock far ahead moves no Event's timestamp (3 in a row are a real
  jump), and a whole-swarm time jump the grid skipped does not count in sim_duration.
- `swarm-bridge monitor`: bad input is one line and exit 2.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from waits import wait_for

from controllers.scenario import load_scenario
from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.offloop import ReliableSender
from swarm_bridge.monitor import MetricsRow
from swarm_bridge.monitor_node import BusMonitor, reporting_gaps


class _GatedPublisher:
    """A publisher whose put() blocks until `gate` is set (a congested BLOCK put)."""

    def __init__(self):
        self.gate = threading.Event()
        self.got: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.gate.wait()
        self.got.append(payload)


def test_reliable_sender_never_blocks_the_caller_and_keeps_order():
    pub = _GatedPublisher()
    rs = ReliableSender(maxlen=100)
    try:
        t0 = time.monotonic()
        for k in range(50):
            rs.put(pub, bytes([k]))
        assert time.monotonic() - t0 < 0.5  # 50 puts while the publisher is stuck
        assert pub.got == []
        pub.gate.set()
        assert rs.flush(5.0)
        assert pub.got == [bytes([k]) for k in range(50)] and rs.sent == 50 and rs.overflow == 0
    finally:
        pub.gate.set()
        rs.close()


def test_reliable_sender_counts_overflow():
    pub = _GatedPublisher()
    rs = ReliableSender(maxlen=10)
    try:
        rs.put(pub, b"first")  # taken by the thread, stuck in put()
        time.sleep(0.1)
        for k in range(25):
            rs.put(pub, bytes([k]))
        assert rs.overflow == 15  # the queue holds the newest 10
        pub.gate.set()
        assert rs.flush(5.0)
        assert pub.got == [b"first"] + [bytes([k]) for k in range(15, 25)]
    finally:
        pub.gate.set()
        rs.close()


def _row(t, n_rep):
    return MetricsRow(t, 0.1, 0.0, 0.0, 0.0, 1.0, np.zeros(3), n_rep, 0)


def test_reporting_gaps():
    rows = [_row(0.1 * k, r) for k, r in enumerate([8, 8, 4, 4, 5, 8, 8, 7, 8, 3])]
    assert reporting_gaps(rows, 8) == [
        {"t_start": 0.2, "t_end": 0.4, "n_reporting_min": 4},
        {"t_start": 0.7, "t_end": 0.7, "n_reporting_min": 7},
        {"t_start": 0.9, "t_end": 0.9, "n_reporting_min": 3},
    ]
    assert reporting_gaps(rows[:2], 8) == []


def _state(scn, i, seq, t):
    p = np.asarray(scn.p_target[i], dtype=float)
    nan3 = np.full(3, np.nan)
    return S.State(agent=i, seq=seq, t_sim=t, t_wall=time.time(), t_meas=t, p_ned=p,
                   q_ned_body=np.array([1.0, 0.0, 0.0, 0.0]), v_body_cmd=nan3, w_body_cmd=nan3,
                   sp_v_ned=np.zeros(3), sp_yaw_rate=0.0, sp_body_rates=nan3, max_bearing_error=0.0,
                   loop_latency=0.002, loop_period=0.02, flags=0, setpoints_sent=seq, rejected=0, stale=0,
                   dropped=0, control_mode=1, flight_mode="OFFBOARD")


@pytest.fixture
def router():
    from swarm_bridge.bus.session import free_tcp_endpoint, open_session

    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep])
    try:
        yield ep, hub
    finally:
        hub.close()


def test_bus_monitor_publishes_the_core_rows_and_reports_lost_agents(router):
    from swarm_bridge.bus.session import BusSubscriber, declare_publisher, declare_token, open_session

    ep, hub = router
    scn = load_scenario("tetra4")
    run = "mon1"
    mon_s = open_session("client", connect=[ep])
    ag_s = [open_session("client", connect=[ep]) for _ in range(scn.n)]
    try:
        metrics = BusSubscriber(hub, keys.metrics(run), expect=S.Metrics, n=scn.n, pull=True)
        events = BusSubscriber(hub, keys.source_event(run, "monitor"), expect=S.Event, n=scn.n, pull=True)
        with BusMonitor(mon_s, run, scn, grid_dt=0.1) as mon:
            tokens = [declare_token(s, keys.alive_agent(run, i)) for i, s in enumerate(ag_s)]
            pubs = [declare_publisher(s, keys.state(run, i)) for i, s in enumerate(ag_s)]
            assert wait_for(lambda: (mon.pump(), len(mon.agents_alive) == scn.n)[1], 5)
            sent = []
            for k in range(30):  # 3 s of sim time at 10 Hz; agent 3 stops after 1 s
                for i in range(scn.n):
                    if i == 3 and k >= 10:
                        continue
                    st = _state(scn, i, k, 0.1 * k)
                    pubs[i].put(st.encode())
                    sent.append(st)
            # rows up to the last grid time every agent passed, and those the wait rule closes
            assert wait_for(lambda: (mon.pump(), len(mon.core.rows) >= 25)[1], 5)
            ref_rows = list(mon.core.rows)
            tokens[3].undeclare()
            assert wait_for(lambda: (mon.pump(), mon.agents_alive == {0, 1, 2})[1], 5)
            summary = mon.summary()
        got = _wait_list(metrics, len(mon.core.rows))  # published: exactly the core's rows
        rows = mon.core.rows
        assert [m.t_sim for m, _ in got] == pytest.approx([r.t_sim for r in rows])
        assert [m.n_reporting for m, _ in got] == [r.n_reporting for r in rows]
        assert [m.bearing_error for m, _ in got] == pytest.approx([r.bearing_error for r in rows])
        assert rows[0].n_reporting == 4  # agent 3 went silent at 0.9 s: never counted after 0.9 + fresh_s
        assert max(r.n_reporting for r in rows if r.t_sim > 0.9 + mon.core.fresh_s + 1e-9) <= 3
        assert summary["agents_lost"] == [3] and summary["peer_lost_events"] == 1
        assert summary["states_received"] == summary["states_published"] == len(sent)
        assert summary["reporting_gaps"] == reporting_gaps(rows, scn.n)
        assert summary["reporting_gaps"][-1]["t_end"] == pytest.approx(rows[-1].t_sim)  # agent 3's silence
        ev = _wait_list(events, 1)
        assert ev[0][0].code == S.EventCode.PEER_LOST and "agent 3" in ev[0][0].text
    finally:
        for s in [mon_s, *ag_s]:
            s.close()


def _clock(t, seq):
    return S.Clock(t, 1.0, seq, time.time())


def test_bus_monitor_gates_the_clock_and_does_not_count_a_skipped_jump(router):
    from swarm_bridge.bus.session import open_session

    ep, _hub = router
    scn = load_scenario("tetra4")
    s = open_session("client", connect=[ep])
    try:
        with BusMonitor(s, "mon2", scn, grid_dt=0.1) as mon:
            key = lambda i: keys.state("mon2", i)  # noqa: E731
            for k in range(11):  # 0 .. 1 s
                mon.handle(_clock(0.1 * k, k), keys.clock("mon2"))
                for i in range(scn.n):
                    mon.handle(_state(scn, i, k, 0.1 * k), key(i))
            assert mon.event_time() == pytest.approx(1.0)
            mon.handle(_clock(1e5, 11), keys.clock("mon2"))  # one forged Clock: dropped, counted
            assert mon.event_time() == pytest.approx(1.0)
            assert mon.summary()["time_jumps"] == 1
            for k in range(3):  # three in a row: the clock really jumped
                mon.handle(_clock(100.0 + 0.1 * k, 12 + k), keys.clock("mon2"))
            assert mon.event_time() == pytest.approx(100.2)
            # the whole swarm jumps to t = 100 s and flies 1 s more: the grid skips the gap
            for k in range(11):
                for i in range(scn.n):
                    mon.handle(_state(scn, i, 11 + k, 100.0 + 0.1 * k), key(i))
            summary = mon.summary()
        assert mon.core.skipped_s > 98.0
        # rows 0 .. 1 s and 100 .. ~101 s: about 2 s flown, not the 100 s between them
        assert summary["sim_duration"] == pytest.approx(mon.core.rows[-1].t_sim - mon.core.skipped_s)
        assert 1.5 < summary["sim_duration"] < 2.5
        assert summary["time_jumps_adopted"] == 1
    finally:
        s.close()


def _wait_list(sub, k, timeout=5.0):
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < k and time.monotonic() < deadline:
        out += sub.poll()
        time.sleep(0.02)
    return out


@pytest.mark.parametrize("args, needle", [
    (["--scenario", "cube8"], "no bus"),
    (["--scenario", "cube8", "--zenoh-connect", "tcp/127.0.0.1:1", "--grid-dt", "0"], "--grid-dt"),
    (["--scenario", "nosuch", "--zenoh-connect", "tcp/127.0.0.1:1"], "nosuch"),
])
def test_monitor_cli_bad_input(args, needle):
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "monitor", *args], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
