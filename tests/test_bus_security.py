"""The bus's authentication and access control (swarm_bridge.bus.security) with real zenoh
sessions on loopback: a router with the run's rules, clients with the run's credentials.

What is checked is what the router forwards: an observer (the recorder's identity, subscribed
to everything) and a subscriber in the router's own session must see every allowed put and
none of the denied ones.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from waits import wait_for

from swarm_bridge.bus import keys, security
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.session import (
    BusError, LivelinessWatcher, declare_token, free_tcp_endpoint, open_session, zenoh_config,
)

RUN = "sectest"
N = 3


def _clock(t):
    return S.Clock(seq=1, t_sim=t, t_wall=time.time(), speedup=1.0).encode()


def _state(i, marker=7):
    z = np.zeros(3)
    return S.State(agent=i, seq=marker, t_sim=1.0, t_wall=time.time(), t_meas=1.0, p_ned=z,
                   q_ned_body=np.array([1.0, 0, 0, 0]), v_body_cmd=z, w_body_cmd=z, sp_v_ned=z,
                   sp_yaw_rate=0.0, sp_body_rates=z).encode()


class _Bus:
    """Router with the run's ACL + helpers to open clients as any role."""

    def __init__(self, tmp, auth, extra_roles=()):
        self.creds = security.RunCredentials.make(tmp / "bus", RUN, security.roles(N) + list(extra_roles), auth=auth)
        self.ep = self.creds.scheme + free_tcp_endpoint()[3:]
        self.router = open_session("router", listen=[self.ep], overrides=security.router_overrides(self.creds))
        self.sessions = [self.router]
        self.at_router: list[tuple[str, bytes]] = []
        self._sub = self.router.declare_subscriber(f"sb/{RUN}/**", lambda s: self.at_router.append(
            (str(s.key_expr), s.payload.to_bytes())))

    def client(self, role):
        s = open_session("client", connect=[self.ep], overrides=security.client_overrides(self.creds, role))
        self.sessions.append(s)
        return s

    def close(self):
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture(params=["mtls", "usrpwd"])
def bus(request, tmp_path):
    b = _Bus(tmp_path, request.param)
    try:
        yield b
    finally:
        b.close()


def test_each_role_publishes_only_its_own_keys(bus):
    seen: list[tuple[str, bytes]] = []
    obs = bus.client("recorder")
    sub = obs.declare_subscriber(f"sb/{RUN}/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
    a1 = bus.client("agent-1")
    sensors = bus.client("sensors")
    time.sleep(0.5)  # declarations reach the router
    allowed = [("agent-1", a1, keys.state(RUN, 1)), ("agent-1", a1, keys.share(RUN, 1)),
               ("agent-1", a1, keys.event(RUN, 1)), ("sensors", sensors, keys.clock(RUN)),
               ("sensors", sensors, keys.camera(RUN, 2)), ("sensors", sensors, keys.range_(RUN, 0)),
               ("sensors", sensors, keys.source_event(RUN, "sitl"))]
    denied = [("agent-1", a1, keys.state(RUN, 2)), ("agent-1", a1, keys.share(RUN, 0)),
              ("agent-1", a1, keys.camera(RUN, 1)), ("agent-1", a1, keys.clock(RUN)),
              ("agent-1", a1, keys.metrics(RUN)), ("agent-1", a1, keys.source_event(RUN, "rehearsal")),
              ("agent-1", a1, "sb/otherrun/agent/1/state"), ("sensors", sensors, keys.state(RUN, 0)),
              ("sensors", sensors, keys.share(RUN, 1)), ("sensors", sensors, keys.metrics(RUN)),
              ("recorder-b", a1, keys.alive_recorder(RUN))]
    for who, s, k in allowed + denied:
        s.put(k, who.encode())
    want = {(k, who.encode()) for who, _, k in allowed}
    assert wait_for(lambda: want <= set(seen) and want <= set(bus.at_router))
    time.sleep(0.5)  # anything denied would have arrived by now as well
    for who, _, k in denied:
        assert (k, who.encode()) not in seen, f"{who} -> {k}: a denied put reached a subscriber"
        assert (k, who.encode()) not in bus.at_router, f"{who} -> {k}: a denied put reached the router's session"
    # the recorder's own put on a key it may not publish stays in its own session (local delivery)
    obs.put(keys.state(RUN, 0), b"recorder")
    time.sleep(0.3)
    assert (keys.state(RUN, 0), b"recorder") not in bus.at_router
    sub.undeclare()


@pytest.mark.parametrize("auth", ["mtls", "usrpwd"])
def test_an_agent_host_publishes_exactly_its_agents_keys(tmp_path, auth):
    role = security.host_role([1, 2])
    assert role == "agents-1-2"
    with pytest.raises(security.SecurityError):
        security.host_role([1, 3])
    bus = _Bus(tmp_path, auth, extra_roles=[role])
    try:
        seen: list[tuple[str, bytes]] = []
        obs = bus.client("recorder")
        obs.declare_subscriber(f"sb/{RUN}/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
        host = bus.client(role)
        time.sleep(0.5)  # declarations reach the router
        allowed = [keys.state(RUN, 1), keys.share(RUN, 1), keys.event(RUN, 1), keys.state(RUN, 2),
                   keys.share(RUN, 2), keys.event(RUN, 2)]
        denied = [keys.state(RUN, 0), keys.share(RUN, 0), keys.camera(RUN, 1), keys.range_(RUN, 2), keys.clock(RUN),
                  keys.metrics(RUN), keys.source_event(RUN, "rehearsal")]
        for k in allowed + denied:
            host.put(k, b"host")
        assert wait_for(lambda: {(k, b"host") for k in allowed} <= set(seen))
        time.sleep(0.5)  # anything denied would have arrived by now as well
        for k in denied:
            assert (k, b"host") not in seen and (k, b"host") not in bus.at_router, f"{role} -> {k}: not denied"
        with LivelinessWatcher(bus.router, keys.alive_all(RUN)) as w:
            tokens = [declare_token(host, keys.alive_agent(RUN, i)) for i in (0, 1, 2)]
            assert w.wait(lambda alive: {keys.alive_agent(RUN, 1), keys.alive_agent(RUN, 2)} <= alive, 5.0)
            time.sleep(0.3)
            assert keys.alive_agent(RUN, 0) not in w.alive
            for t in tokens:
                t.undeclare()
    finally:
        bus.close()


def test_liveliness_tokens_only_for_own_identity(bus):
    a1 = bus.client("agent-1")
    with LivelinessWatcher(bus.router, keys.alive_all(RUN)) as w:
        t_own = declare_token(a1, keys.alive_agent(RUN, 1))
        t_other = declare_token(a1, keys.alive_agent(RUN, 2))
        assert w.wait(lambda alive: keys.alive_agent(RUN, 1) in alive, 5.0)
        time.sleep(0.3)
        assert keys.alive_agent(RUN, 2) not in w.alive
        t_own.undeclare()
        t_other.undeclare()


def test_forged_messages_never_decode_at_the_router(bus):
    """Decoded-content check: the router's session sees agent 1's own State, never its
    forgeries of agent 2's State or of a Clock a day ahead."""
    a1 = bus.client("agent-1")
    time.sleep(0.3)
    a1.put(keys.state(RUN, 2), _state(2, marker=666))
    a1.put(keys.clock(RUN), _clock(1e5))
    a1.put(keys.state(RUN, 1), _state(1, marker=1))
    assert wait_for(lambda: any(k == keys.state(RUN, 1) for k, _ in bus.at_router))
    time.sleep(0.3)
    got = [S.decode(p) for _, p in bus.at_router]
    assert [(type(m).__name__, m.agent, m.seq) for m in got] == [("State", 1, 1)]


def test_unauthenticated_and_foreign_clients_are_refused(bus, tmp_path):
    port = bus.ep.rsplit(":", 1)[1]
    # no credentials at all, on either protocol
    for ep in (f"tcp/127.0.0.1:{port}", f"tls/127.0.0.1:{port}"):
        extra = {"transport/link/tls/root_ca_certificate": str(bus.creds.ca_path)} if (
            ep.startswith("tls") and bus.creds.ca_path) else None
        with pytest.raises(BusError):
            open_session("client", connect=[ep], overrides=extra).close()
    # credentials of another run (another CA / other passwords) for the same role
    other = security.RunCredentials.make(tmp_path / "other", RUN, security.roles(N), auth=bus.creds.auth)
    with pytest.raises(BusError):
        open_session("client", connect=[bus.ep], overrides=security.client_overrides(other, "agent-1")).close()
    # the right ones work
    bus.client("agent-1")


def test_credentials_files_and_acl_shape(tmp_path):
    creds = security.RunCredentials.make(tmp_path / "b", RUN, security.roles(2))
    for ident in creds.identities.values():
        assert ident.key_path.stat().st_mode & 0o077 == 0, f"{ident.key_path} readable by others"
    assert (tmp_path / "b").stat().st_mode & 0o077 == 0
    path = security.write_client_config(creds, "agent-0", tmp_path / "a0.json5", connect=["tls/127.0.0.1:1"])
    conf = zenoh_config(config_file=path)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert "ca.key" not in path.read_text()  # a client never learns the CA's key
    rules = security.acl(RUN, creds.subjects())
    assert rules["default_permission"] == "deny"
    with pytest.raises(security.SecurityError):
        security.role_grants(RUN, "agent-x")


def test_config_without_mode_connects_as_client(tmp_path):
    """A zenoh file with only an auth section and connect endpoints: the session is a client of
    the router (it receives), not a peer that silently gets nothing."""
    f = tmp_path / "auth.json5"
    f.write_text('{ transport: { auth: { usrpwd: { user: "u", password: "p" } } } }')
    assert json.loads(zenoh_config(connect=["tcp/127.0.0.1:7447"], config_file=f).get_json("mode")) == "client"
    assert json.loads(zenoh_config(listen=["tcp/127.0.0.1:7447"], config_file=f).get_json("mode")) == "peer"


def test_linked_routers_each_enforce_their_clients_rules(tmp_path):
    """Ground-station router <- a vehicle host's router <- agent 1 (several machines, one router
    each): agent 1's own State crosses both routers, its forgery is dropped at its own router."""
    creds = security.RunCredentials.make(tmp_path / "bus", RUN, security.roles(N))
    gs_ep = "tls" + free_tcp_endpoint()[3:]
    host_ep = "tls" + free_tcp_endpoint()[3:]
    ov = security.router_overrides(creds)
    gs = open_session("router", listen=[gs_ep], overrides=ov)
    host = open_session("router", listen=[host_ep], connect=[gs_ep], overrides=ov)
    a1 = open_session("client", connect=[host_ep], overrides=security.client_overrides(creds, "agent-1"))
    try:
        got: list[str] = []
        sub = gs.declare_subscriber(f"sb/{RUN}/**", lambda s: got.append(str(s.key_expr)))
        time.sleep(1.0)  # declarations propagate over both links
        a1.put(keys.state(RUN, 2), b"forged")
        a1.put(keys.state(RUN, 1), b"own")
        assert wait_for(lambda: keys.state(RUN, 1) in got)
        time.sleep(0.3)
        assert got == [keys.state(RUN, 1)]
        sub.undeclare()
    finally:
        for s in (a1, host, gs):
            s.close()
