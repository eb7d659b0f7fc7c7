"""swarm_bridge.bus.router_links: a ground-station router and an agent host's router linked with
mutual TLS from one run's CA, each enforcing its access control; real zenoh sessions on loopback.

- an agent's State crosses both routers to a ground-station subscriber;
- the same agent putting on another agent's key (of its own host or of another host) is dropped
  by its host's router; the host router itself (its identity) can only forward its agents' keys;
- a plain tcp client finds nothing to talk to, a TLS client with a certificate of another CA is
  refused.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.router_links import host_router_role, write_tree
from swarm_bridge.bus.session import BusError, BusSubscriber, declare_publisher, open_session
from swarm_bridge.procs import free_tcp_port

RUN = "links1"
PLACEMENT = {"h1": [0, 1], "h2": [2, 3]}


def _state(i: int, seq: int) -> bytes:
    nan3 = np.full(3, np.nan)
    return S.State(agent=i, seq=seq, t_sim=0.1 * seq, t_wall=time.time(), t_meas=0.0, p_ned=np.zeros(3),
                   q_ned_body=np.array([1.0, 0, 0, 0]), v_body_cmd=nan3, w_body_cmd=nan3, sp_v_ned=np.zeros(3),
                   sp_yaw_rate=0.0, sp_body_rates=nan3, max_bearing_error=0.0, loop_latency=0.0,
                   loop_period=0.02, flags=0, setpoints_sent=0, rejected=0, stale=0, dropped=0,
                   control_mode=1, flight_mode="OFFBOARD").encode()


@pytest.fixture
def tree(tmp_path):
    t = write_tree(tmp_path / "bus", RUN, 4, PLACEMENT, ["127.0.0.1"])
    p_gs, p_h1 = free_tcp_port(), free_tcp_port()
    gs = open_session("router", listen=[f"tls/127.0.0.1:{p_gs}"], config_file=t.router["gs"])
    h1 = open_session("router", listen=[f"tls/127.0.0.1:{p_h1}"], connect=[f"tls/127.0.0.1:{p_gs}"],
                      config_file=t.router["h1"])
    opened = [gs, h1]
    try:
        yield t, p_gs, p_h1, opened
    finally:
        for s in reversed(opened):
            s.close()


def _collect(sub, timeout=3.0):
    out = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out += sub.poll()
        time.sleep(0.02)
    return out


def test_agent_state_crosses_both_routers_and_foreign_keys_are_dropped(tree):
    t, p_gs, p_h1, opened = tree
    mon = open_session(None, connect=[f"tls/127.0.0.1:{p_gs}"], config_file=t["monitor"], connect_timeout_s=5)
    ag0 = open_session(None, connect=[f"tls/127.0.0.1:{p_h1}"], config_file=t["agent-0"], connect_timeout_s=5)
    opened += [mon, ag0]
    sub = BusSubscriber(mon, keys.all_agents(RUN, "state"), n=4, pull=True)
    time.sleep(1.5)  # the routers exchange the subscription (the link retries every second)
    own = declare_publisher(ag0, keys.state(RUN, 0))
    same_host = declare_publisher(ag0, keys.state(RUN, 1))  # agent 1 is on h1 too
    other_host = declare_publisher(ag0, keys.state(RUN, 2))  # agent 2 is on h2
    for k in range(5):
        own.put(_state(0, k))
        same_host.put(_state(1, k))
        other_host.put(_state(2, k))
    got = _collect(sub)
    assert sorted({key for _, key in got}) == [keys.state(RUN, 0)]
    assert len(got) == 5


def test_host_router_identity_may_forward_only_its_agents(tree):
    t, p_gs, _, opened = tree
    # a client presenting h1's router certificate straight to the ground station (a rogue
    # process on h1 with the router's key) still cannot put for h2's agents
    from swarm_bridge.bus import security

    creds_dir = t.router["h1"].parent
    rogue = open_session("client", connect=[f"tls/127.0.0.1:{p_gs}"], connect_timeout_s=5, overrides={
        "transport/link/tls": {"root_ca_certificate": str(creds_dir / "ca.pem"), "enable_mtls": True,
                               "connect_private_key": str(creds_dir / f"{host_router_role('h1')}.key"),
                               "connect_certificate": str(creds_dir / f"{host_router_role('h1')}.pem")}})
    mon = open_session(None, connect=[f"tls/127.0.0.1:{p_gs}"], config_file=t["monitor"], connect_timeout_s=5)
    opened += [rogue, mon]
    sub = BusSubscriber(mon, keys.all_agents(RUN, "state"), n=4, pull=True)
    time.sleep(0.5)
    for i in (1, 2):
        declare_publisher(rogue, keys.state(RUN, i)).put(_state(i, 0))
    declare_publisher(rogue, keys.camera(RUN, 0)).put(b"SB\x01\x02\x00\x00\x00\x00")  # a sensors' key
    got = _collect(sub, 2.0)
    assert [key for _, key in got] == [keys.state(RUN, 1)]
    assert security.ROUTER == "router"


def test_plain_or_foreign_clients_cannot_join(tree, tmp_path):
    t, p_gs, _, _ = tree
    with pytest.raises(BusError):
        open_session("client", connect=[f"tcp/127.0.0.1:{p_gs}"], connect_timeout_s=2).close()
    other = write_tree(tmp_path / "other", RUN, 4, PLACEMENT, ["127.0.0.1"])  # another run's CA
    with pytest.raises(BusError):
        open_session(None, connect=[f"tls/127.0.0.1:{p_gs}"], config_file=other["agent-0"],
                     connect_timeout_s=2).close()
