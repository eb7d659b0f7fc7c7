"""Zenoh sessions for the bus: explicit endpoints, scouting always off, decoding subscribers.

- `zenoh_config(mode, listen, connect, config_file, fast_lease)` builds a `zenoh.Config`; a json5
  file (TLS, `transport/auth/usrpwd`, `access_control`, ...) is passed through, then multicast
  and gossip scouting are forced off (discovery never leaves the given endpoints).
- `open_session(...)` opens it; failures (port in use, bad endpoint, no router) become one-line
  `BusError`s (a `UserError`: the CLI prints the line and exits 2).
- `BusSubscriber` decodes every sample with the schema, counts payloads it rejects, and hands
  messages to a callback or a bounded FIFO (decoded in zenoh's thread), or (`pull=True`) leaves
  the raw samples in zenoh's channel until the owner polls and decodes them in a batch on its
  own thread; it never raises into zenoh.
- `declare_token` / `LivelinessWatcher` for liveliness, `serve` / `serve_formation` /
  `query_formation` for the formation queryable, `declare_publisher` with
  CongestionControl.BLOCK (reliable: nothing dropped silently) by default.

This module holds the configuration, opening, publishing and teardown; the subscriber is in
`bus/subscriber.py`, liveliness in `bus/liveliness.py`, the queryables in `bus/queryables.py`
(all importable from here).
"""

from __future__ import annotations

import json
import os
import re
from typing import Sequence

import zenoh

from swarm_bridge.errors import UserError  # noqa: F401  (BusError is one)

from .errors import BusError
from swarm_bridge.procs import free_tcp_endpoint  # noqa: F401  (importable from here)


__all__ = [
    "BusError", "zenoh_config", "open_session", "free_tcp_endpoint", "check_endpoint",
    "BusSubscriber", "declare_publisher", "declare_token", "LivelinessWatcher",
    "serve", "serve_formation", "query_formation", "FAST_LEASE_MS", "FAST_KEEP_ALIVE", "make_zid", "batch_towards",
]

FAST_LEASE_MS = 1000  # transport/link/tx/lease: a hung peer is declared gone after ~0.8 s
FAST_KEEP_ALIVE = 4

_DEFAULT_LISTEN = zenoh.Config().get_json("listen/endpoints")  # zenoh's per-mode defaults (all interfaces)
_DATA_QUEUE = "transport/link/tx/queue/size/data"
_DEFAULT_DATA_QUEUE = zenoh.Config().get_json(_DATA_QUEUE)
DATA_QUEUE_BATCHES = 16  # zenoh's maximum (its default: 2)
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|unixpipe|serial|vsock)/[^\s]+$")


def _zerr_line(e: BaseException) -> str:
    """zenoh's error text without its Rust source location, on one line."""
    s = str(e)
    s = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", s)
    s = " ".join(s.split())
    return s.strip(" '\"") or type(e).__name__


def check_endpoint(ep: str) -> str:
    """Return ep if it looks like `<protocol>/<address>` (e.g. tcp/127.0.0.1:7447), else BusError."""
    if not isinstance(ep, str) or not _ENDPOINT.match(ep):
        raise BusError(f"endpoint {ep!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    return ep


def zenoh_config(
    mode: str | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | os.PathLike | None = None,
    fast_lease: bool = False,
    connect_timeout_s: float | None = None,
    zid: str | None = None,
    overrides: dict | None = None,
) -> zenoh.Config:
    """A zenoh.Config with explicit endpoints and multicast + gossip scouting off.

    mode: "peer" | "client" | "router"; None = the file's mode, else "client" when only
    `connect` endpoints are given (a process reaching a router), else "peer". listen/connect: endpoints like "tcp/127.0.0.1:7447";
    given ones replace the file's. config_file: a zenoh json5 config (TLS, auth, ACL ...),
    loaded first; a bad file raises BusError naming the file. fast_lease: transport lease 1 s,
    keep_alive 4 (a hung peer is detected in ~1 s instead of ~10 s). connect_timeout_s: how
    long a client keeps trying to reach its router when opening (default: zenoh's, fails fast).
    zid: the session's zenoh id (lowercase hex, no leading zero; see `make_zid`), so a router's
    per-peer rules (`qos/network` zids) can name it. overrides: {config path: JSON value}
    inserted last, e.g. {"qos/network": [...]}.
    """
    if zid is not None and not re.fullmatch(r"[1-9a-f][0-9a-f]{0,31}", zid):
        raise BusError(f"zenoh id {zid!r}: 1-32 lowercase hex digits, no leading zero")
    if mode is not None and mode not in ("peer", "client", "router"):
        raise BusError(f"zenoh mode {mode!r}: one of peer, client, router")
    if config_file is not None:
        path = os.fspath(config_file)
        if not os.path.isfile(path):
            raise BusError(f"zenoh config {path}: file not found")
        try:
            conf = zenoh.Config.from_file(path)
        except Exception as e:  # zenoh.ZError: json5 syntax, unknown key, bad value
            raise BusError(f"zenoh config {path}: {_zerr_line(e)}") from None
    else:
        conf = zenoh.Config()
    listen = [check_endpoint(ep) for ep in listen]
    connect = [check_endpoint(ep) for ep in connect]
    try:
        if mode is not None or _file_mode(conf) is None:
            # a file without a mode (e.g. only TLS or `transport/auth`) does not turn a process
            # that connects to a router into a peer that receives nothing: connect-only -> client
            conf.insert_json5("mode", json.dumps(mode or ("client" if connect and not listen else "peer")))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        elif config_file is None or conf.get_json("listen/endpoints") == _DEFAULT_LISTEN:
            # no implicit tcp/[::]:0 (peer) or tcp/[::]:7447 (router) listener on every interface:
            # a session listens nowhere unless asked (it still reaches others via connect endpoints)
            conf.insert_json5("listen/endpoints", json.dumps([]))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if conf.get_json(_DATA_QUEUE) == _DEFAULT_DATA_QUEUE:
            # DROP (streaming) puts are dropped only when this queue is full: a few ms of a
            # starved TX thread must not cost measurements, a partitioned link still drops
            conf.insert_json5(_DATA_QUEUE, str(DATA_QUEUE_BATCHES))
        if connect_timeout_s is not None:
            conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_s * 1000)))
        if fast_lease:
            conf.insert_json5("transport/link/tx/lease", str(FAST_LEASE_MS))
            conf.insert_json5("transport/link/tx/keep_alive", str(FAST_KEEP_ALIVE))
        if zid is not None:
            conf.insert_json5("id", json.dumps(zid))
        for path, value in (overrides or {}).items():
            conf.insert_json5(path, json.dumps(value))
    except Exception as e:
        raise BusError(f"zenoh config: {_zerr_line(e)}") from None
    return conf


def _file_mode(conf: zenoh.Config) -> str | None:
    try:
        return json.loads(conf.get_json("mode"))
    except Exception:
        return None


def open_session(
    mode: str | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    **options,
) -> zenoh.Session:
    """Open a zenoh session; one-line BusError on failure. options: `zenoh_config`'s other
    keywords (config_file, fast_lease, connect_timeout_s, zid, overrides)."""
    conf = zenoh_config(mode, listen, connect, **options)
    try:
        return zenoh.open(conf)
    except Exception as e:
        msg = _zerr_line(e)
        where = ", ".join(list(listen) + list(connect)) or "(config file endpoints)"
        if "Address already in use" in msg or "address already in use" in msg.lower():
            raise BusError(f"cannot listen on {', '.join(listen) or where}: address already in use") from None
        raise BusError(f"zenoh {mode or 'session'} ({where}): {msg}") from None


def make_zid() -> str:
    """A fresh random zenoh id (128-bit lowercase hex, no leading zero)."""
    import secrets

    return f"{secrets.randbits(127) | (1 << 127):x}"


def batch_towards(zids: Sequence[str], key_expr: str = "**", block: bool = True,
                  rule_id: str = "batch_towards") -> list[dict]:
    """`qos/network` rules for a router: PUTs on `key_expr` it forwards to the sessions `zids`
    lose the express flag, so they travel in batches (several messages per write and per
    read on both sides) instead of one frame each. block=True also makes them BLOCK: for a
    recorder on the router's machine, which needs throughput and every message (streaming data
    is DROP elsewhere: a recorder that falls behind for a moment must not lose it; it queues).
    block=False keeps each publisher's congestion control: for processes hosting many agents,
    whose express frames, one per message, would fill the router's queue towards them (16
    batches) within milliseconds of a busy moment and be dropped.
    Publishers and every other route keep their own QoS."""
    overwrite = {"express": False, **({"congestion_control": "block"} if block else {})}
    return [{"id": rule_id, "zids": list(zids), "messages": ["put"], "flows": ["egress"],
             "key_exprs": [key_expr], "overwrite": overwrite}]


# ------------------------------------------------------------------ publishing

def declare_publisher(session: zenoh.Session, key_expr: str, block: bool = True, express: bool = True):
    """A publisher; block=True uses CongestionControl.BLOCK (state, commands, measurements:
    nothing is silently dropped). express=True sends each message without batching delay."""
    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
    return session.declare_publisher(key_expr, congestion_control=cc, express=express)


# ------------------------------------------------------------------ teardown

def release(*objs) -> None:
    """Undeclare zenoh publishers / tokens / queryables (None skipped), then close sessions, never
    raising: teardown in `finally` must reach every object (one may already be gone)."""
    for obj in objs:
        if obj is None:
            continue
        try:
            (obj.close if isinstance(obj, zenoh.Session) else obj.undeclare)()
        except Exception:
            pass


# The bus's other parts, importable from here as before (none of them imports this module).
from .subscriber import BusSubscriber  # noqa: E402
from .liveliness import LivelinessWatcher, declare_token  # noqa: E402
from .queryables import query_formation, serve, serve_formation  # noqa: E402
