"""Bus sessions against real zenoh peers on 127.0.0.1 (free ports, scouting off), and the router command."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import Camera, Clock, Event, Formation, State
from swarm_bridge.bus.session import (
    BusError, BusSubscriber, LivelinessWatcher, declare_publisher, declare_token, free_tcp_endpoint,
    open_session, query_formation, serve_formation, zenoh_config,
)

PY = sys.executable
RUN = "t"


def cam(seq: int, agent: int = 1) -> Camera:
    return Camera(agent, seq, 0.01 * seq, time.time(), np.array([0, 2]), np.array([[1.0, 0, 0], [0, 1.0, 0]]), np.zeros(2))


@pytest.fixture
def pair():
    """Two peers: `a` listens on a free loopback port, `b` connects to it."""
    ep = free_tcp_endpoint()
    a = open_session("peer", listen=[ep])
    b = None
    try:
        b = open_session("peer", connect=[ep])
        yield a, b, ep
    finally:
        if b is not None:
            b.close()
        a.close()


def _wait_matched(sub: BusSubscriber, pub, make, timeout: float = 5.0) -> int:
    """Publish probes until the subscriber has seen one (route established); returns probes sent."""
    deadline = time.monotonic() + timeout
    k = 0
    while sub.received == 0:
        assert time.monotonic() < deadline, "no route between the sessions"
        pub.put(make(k).encode())
        k += 1
        time.sleep(0.02)
    return k


def _collect_until(sub: BusSubscriber, done, timeout: float = 5.0) -> list:
    """Messages from sub's FIFO until done(msg) is true for one of them (probes included)."""
    out, deadline = [], time.monotonic() + timeout
    while True:
        item = sub.get(max(0.0, deadline - time.monotonic()))
        assert item is not None, f"timed out after {len(out)} messages"
        out.append(item[0])
        if done(item[0]):
            return out


def test_config_forces_scouting_off_and_explicit_endpoints(tmp_path):
    conf = zenoh_config("client", connect=["tcp/127.0.0.1:1234"], fast_lease=True)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1234"]
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1000
    # a config file turning scouting ON is overridden; its other settings pass through
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "router", scouting: { multicast: { enabled: true }, gossip: { enabled: true } },'
                 ' listen: { endpoints: ["tcp/127.0.0.1:9"] }, queries_default_timeout: 1234 }')
    conf = zenoh_config(config_file=f)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("queries_default_timeout")) == 1234
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9"]
    # never zenoh's implicit listeners on every interface (tcp/[::]:0, tcp/[::]:7447)
    f.write_text('{ mode: "peer", queries_default_timeout: 1234 }')
    assert json.loads(zenoh_config(config_file=f).get_json("listen/endpoints")) == []
    assert json.loads(zenoh_config("router").get_json("listen/endpoints")) == []


@pytest.mark.parametrize("text", ["{ mode: 'peer', ", "{ bogus_key: 1 }", "{ mode: 'flying' }"])
def test_bad_config_file_is_one_line(tmp_path, text):
    f = tmp_path / "bad.json5"
    f.write_text(text)
    with pytest.raises(BusError) as ei:
        zenoh_config(config_file=f)
    msg = str(ei.value)
    assert "\n" not in msg and str(f) in msg and ".rs:" not in msg
    with pytest.raises(BusError, match="not found"):
        zenoh_config(config_file=tmp_path / "missing.json5")
    with pytest.raises(BusError, match="endpoint"):
        zenoh_config(connect=["127.0.0.1:7447"])


def test_port_in_use_is_bus_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(BusError, match="already in use"):
            open_session("router", listen=[ep])


def test_two_peers_exchange_and_malformed_payloads_are_counted(pair):
    a, b, _ = pair
    with BusSubscriber(b, keys.all_agents(RUN, "camera"), n=4, expect=Camera) as sub:
        pub = declare_publisher(a, keys.camera(RUN, 1))
        probes = _wait_matched(sub, pub, cam)
        bad = [b"", b"garbage", cam(0).encode()[:-1], b"SB\x02" + cam(0).encode()[3:],  # truncated, version 2
               cam(0, agent=7).encode(),  # id out of range for n=4
               Clock(1.0).encode()]  # wrong type on this key (expect=Camera)
        for payload in bad:
            pub.put(payload)
        for k in range(50):
            pub.put(cam(1000 + k).encode())
        msgs = _collect_until(sub, lambda m: m.seq == 1049)
        assert [m.seq for m in msgs if m.seq >= 1000] == list(range(1000, 1050))  # BLOCK + reliable: all, in order
        assert sub.rejected == len(bad)
        assert sub.rejected_by == {"length": 3, "version": 1, "invalid": 1, "type": 1}
        assert probes >= 1
        assert sub.callback_errors == 0


def test_callback_exceptions_never_escape(pair):
    a, b, _ = pair
    seen = []

    def cb(msg, key):
        seen.append(msg.seq)
        if msg.seq % 2:
            raise RuntimeError("consumer bug")

    with BusSubscriber(b, keys.state(RUN, 0), cb) as sub:
        pub = declare_publisher(a, keys.state(RUN, 0))
        deadline = time.monotonic() + 5
        while not seen:
            assert time.monotonic() < deadline
            pub.put(State(agent=0, seq=0, t_sim=0.0).encode())
            time.sleep(0.02)
        for k in range(1, 11):
            pub.put(State(agent=0, seq=k, t_sim=0.0).encode())
        assert sub.wait_for(lambda: 10 in seen, 5.0)
        assert sub.callback_errors == 5


def test_formation_queryable(pair):
    from controllers.scenario import load_scenario

    a, b, _ = pair
    f = Formation.from_scenario(load_scenario("cube8"))
    q = serve_formation(a, RUN, f)
    try:
        g = query_formation(b, RUN, timeout=5.0, n=8)
        assert g.name == "cube8" and np.array_equal(g.p_target, f.p_target)
    finally:
        q.undeclare()
    with pytest.raises(BusError, match="formation"):
        query_formation(b, RUN, timeout=0.3)


_TOKEN_OWNER = textwrap.dedent("""
    import sys, time
    from swarm_bridge.bus.session import open_session, declare_token
    s = open_session("peer", connect=[sys.argv[1]])
    tok = declare_token(s, sys.argv[2])
    print("ready", flush=True)
    time.sleep(60)
""")


def test_liveliness_token_put_and_delete_when_owner_killed(pair):
    a, _, listen_ep = pair
    key = keys.alive_agent(RUN, 3)
    events = []
    with LivelinessWatcher(a, keys.alive_all(RUN), on_put=lambda k: events.append(("put", k)),
                           on_delete=lambda k: events.append(("delete", k))) as w:
        proc = subprocess.Popen([PY, "-c", _TOKEN_OWNER, listen_ep, key], stdout=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            assert w.wait(lambda alive: key in alive, 10.0)
            t_kill = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            assert w.wait(lambda alive: key not in alive, 10.0)
            assert w.events[-1][0] == "delete" and w.events[-1][2] - t_kill < 5.0
            assert events == [("put", key), ("delete", key)]
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)


# ------------------------------------------------------------------ router command

def _start_router(*args: str) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "swarm_bridge.cli", "router", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _stop(proc: subprocess.Popen, sig=signal.SIGTERM) -> int:
    if proc.poll() is None:
        os.killpg(proc.pid, sig)
    try:
        return proc.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        return proc.wait(5)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_router_relays_between_two_clients(sig):
    ep = free_tcp_endpoint()
    proc = _start_router("--listen", ep)
    c1 = c2 = None
    try:
        line = proc.stdout.readline()
        assert line.strip() == f"swarm-bridge router: listening on {ep}"
        c1 = open_session("client", connect=[ep])
        c2 = open_session("client", connect=[ep])
        with BusSubscriber(c2, keys.source_event(RUN, "*"), expect=Event) as sub:
            pub = declare_publisher(c1, keys.source_event(RUN, "sitl"))
            probes = _wait_matched(sub, pub, lambda k: Event(-1, float(k), text="probe"))
            for k in range(20):
                pub.put(Event(-1, float(k), text=f"m{k}").encode())
            msgs = _collect_until(sub, lambda m: m.text == "m19")
            assert [m.text for m in msgs if m.text != "probe"] == [f"m{k}" for k in range(20)]
            assert probes >= 1
    finally:
        for c in (c1, c2):
            if c is not None:
                c.close()
        rc = _stop(proc, sig)
    assert rc == 0, proc.stderr.read()


def test_router_port_in_use_exits_2():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        proc = _start_router("--listen", ep)
        try:
            rc = proc.wait(20)
            err = proc.stderr.read()
        finally:
            _stop(proc)
    assert rc == 2
    assert err.count("\n") == 1 and "already in use" in err and "Traceback" not in err


def test_router_with_usrpwd_config_file_authenticates_clients(tmp_path):
    (tmp_path / "users.txt").write_text("alice:secret\n")
    (tmp_path / "router.json5").write_text(
        '{ transport: { auth: { usrpwd: { user: "router", password: "rpw", dictionary_file: "%s" } } } }'
        % (tmp_path / "users.txt"))
    (tmp_path / "good.json5").write_text('{ transport: { auth: { usrpwd: { user: "alice", password: "secret" } } } }')
    (tmp_path / "bad.json5").write_text('{ transport: { auth: { usrpwd: { user: "alice", password: "wrong" } } } }')
    ep = free_tcp_endpoint()
    proc = _start_router("--listen", ep, "--config", str(tmp_path / "router.json5"))
    try:
        assert proc.stdout.readline().strip() == f"swarm-bridge router: listening on {ep}"
        good = open_session("client", connect=[ep], config_file=tmp_path / "good.json5")
        good.close()
        for conf in (tmp_path / "bad.json5", None):
            with pytest.raises(BusError, match="connect"):
                open_session("client", connect=[ep], config_file=conf)
    finally:
        rc = _stop(proc)
    assert rc == 0


def test_fast_lease_detects_a_hung_owner_quickly():
    """A SIGSTOPped owner keeps its TCP socket open: only the lease (1 s with fast_lease) ends its token."""
    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep], fast_lease=True)
    owner = textwrap.dedent("""
        import sys, time
        from swarm_bridge.bus.session import open_session, declare_token
        s = open_session("client", connect=[sys.argv[1]], fast_lease=True)
        tok = declare_token(s, sys.argv[2])
        print("ready", flush=True)
        time.sleep(60)
    """)
    key = keys.alive_agent(RUN, 0)
    proc = None
    try:
        with LivelinessWatcher(hub, keys.alive_all(RUN)) as w:
            proc = subprocess.Popen([PY, "-c", owner, ep, key], stdout=subprocess.PIPE, text=True, start_new_session=True)
            assert proc.stdout.readline().strip() == "ready"
            assert w.wait(lambda alive: key in alive, 10.0)
            t0 = time.monotonic()
            os.kill(proc.pid, signal.SIGSTOP)
            assert w.wait(lambda alive: key not in alive, 5.0)
            assert time.monotonic() - t0 < 3.0  # lease 1 s (default lease would take ~10 s)
    finally:
        if proc is not None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
        hub.close()


def test_router_bad_input_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'router', ")
    for args, pattern in ((["--listen", free_tcp_endpoint(), "--config", str(bad)], str(bad)),
                          (["--listen", "127.0.0.1:7447"], "endpoint")):
        proc = _start_router(*args)
        try:
            rc = proc.wait(20)
            err = proc.stderr.read()
        finally:
            _stop(proc)
        assert rc == 2 and err.count("\n") == 1 and pattern in err and "Traceback" not in err, err


def test_bounded_fifo_drops_oldest_and_counts(pair):
    a, b, _ = pair
    with BusSubscriber(b, keys.camera(RUN, 1), n=4, maxlen=5) as sub:
        pub = declare_publisher(a, keys.camera(RUN, 1))
        _wait_matched(sub, pub, cam)
        time.sleep(0.1)  # let in-flight probes land
        sub.drain()
        r0, o0 = sub.received, sub.overflow
        for k in range(100, 120):
            pub.put(cam(k).encode())
        assert sub.wait_for(lambda: sub.received - r0 >= 20, 5.0)
        assert sub.overflow - o0 == 15
        assert [m.seq for m, _ in sub.drain()] == list(range(115, 120))
        assert sub.get(timeout=0) is None


def test_liveliness_history_reports_existing_tokens(pair):
    a, b, _ = pair
    tok = declare_token(b, keys.alive_recorder(RUN))
    try:
        with LivelinessWatcher(a, keys.alive_all(RUN), history=True) as w:
            assert w.wait(lambda alive: keys.alive_recorder(RUN) in alive, 5.0)
        tok.undeclare()
        tok = None
        with LivelinessWatcher(a, keys.alive_all(RUN), history=True) as w2:
            time.sleep(0.2)
            assert keys.alive_recorder(RUN) not in w2.alive
    finally:
        if tok is not None:
            tok.undeclare()


def _poll_until(sub: BusSubscriber, done, timeout: float = 5.0) -> list:
    """Pull mode: poll() until done(msg) for one of the messages; returns every message polled."""
    out, deadline = [], time.monotonic() + timeout
    while not any(done(m) for m, _ in out):
        assert time.monotonic() < deadline, f"timed out after {len(out)} messages"
        out.extend(sub.poll())
        time.sleep(0.01)
    return out


def test_pull_mode_decodes_only_when_polled_in_order_and_counts_rejections(pair):
    a, b, _ = pair
    with BusSubscriber(b, keys.all_agents(RUN, "camera"), n=4, expect=Camera, pull=True) as sub:
        pub = declare_publisher(a, keys.camera(RUN, 1))
        deadline = time.monotonic() + 5
        while not sub.poll():  # probes until the route exists
            assert time.monotonic() < deadline, "no route between the sessions"
            pub.put(cam(0).encode())
            time.sleep(0.02)
        time.sleep(0.1)
        sub.poll()  # in-flight probes
        r0 = sub.received
        bad = [b"garbage", cam(0, agent=7).encode(), Clock(1.0).encode()]
        for payload in bad:
            pub.put(payload)
        for k in range(50):
            pub.put(cam(1000 + k).encode())
        time.sleep(0.3)
        # nothing is decoded (or counted) in zenoh's threads: it waits for the owner's poll
        assert sub.received == r0 and sub.rejected == 0
        msgs = _poll_until(sub, lambda m: m.seq == 1049)
        assert [m.seq for m, _ in msgs] == list(range(1000, 1050))  # BLOCK + reliable: all, in order
        assert all(key == keys.camera(RUN, 1) for _, key in msgs)
        assert sub.received - r0 == 50
        assert sub.rejected == len(bad)
        assert sub.rejected_by == {"length": 1, "invalid": 1, "type": 1}
        assert sub.poll() == [] and sub.get(timeout=0) is None


def test_pull_mode_latest_per_key_and_get(pair):
    a, b, _ = pair
    with BusSubscriber(b, keys.all_agents(RUN, "camera"), n=4, expect=Camera, pull=True) as sub:
        pubs = {i: declare_publisher(a, keys.camera(RUN, i)) for i in (1, 3)}
        deadline = time.monotonic() + 5
        while not sub.poll():
            assert time.monotonic() < deadline, "no route between the sessions"
            pubs[1].put(cam(0, agent=1).encode())
            time.sleep(0.02)
        time.sleep(0.1)
        sub.poll()
        for k in range(1, 6):
            pubs[1].put(cam(k, agent=1).encode())
            pubs[3].put(cam(10 + k, agent=3).encode())
        pubs[3].put(b"garbage")  # newest on key 3 is malformed: the latest VALID one is kept, the bad one counted
        time.sleep(0.3)
        latest = sub.poll_latest()
        assert {k: m.seq for k, m in latest.items()} == {keys.camera(RUN, 1): 5, keys.camera(RUN, 3): 15}
        assert sub.rejected == 1
        pubs[1].put(cam(42, agent=1).encode())
        got = sub.get(timeout=5.0)
        assert got is not None and got[0].seq == 42
    assert sub.poll() == []  # closed: nothing, no error
    with pytest.raises(ValueError):
        BusSubscriber(b, keys.camera(RUN, 1), lambda m, k: None, pull=True)
