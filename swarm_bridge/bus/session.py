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
"""

from __future__ import annotations

import collections
import json
import os
import re
import socket
import threading
import time
from typing import Callable, Sequence

import zenoh

from swarm_bridge.errors import UserError

from . import keys
from .schema import Formation, Message, SchemaError, decode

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


class BusError(UserError):
    """A bus setup problem a user can fix (port in use, bad config file, unreachable router)."""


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
    config_file: str | os.PathLike | None = None,
    fast_lease: bool = False,
    connect_timeout_s: float | None = None,
    zid: str | None = None,
    overrides: dict | None = None,
) -> zenoh.Session:
    """Open a zenoh session (see `zenoh_config`); one-line BusError on failure."""
    conf = zenoh_config(mode, listen, connect, config_file, fast_lease, connect_timeout_s, zid, overrides)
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


def batch_towards(zids: Sequence[str], key_expr: str = "**") -> list[dict]:
    """`qos/network` rules for a router: PUTs on `key_expr` it forwards to the sessions `zids`
    lose the express flag, so they travel in batches (several messages per write and per
    read on both sides) instead of one frame each, and are BLOCK: for a recorder on the
    router's machine, which needs throughput and every message (streaming data is DROP
    elsewhere: a recorder that falls behind for a moment must not lose it; it queues).
    Publishers and every other route keep their own QoS."""
    return [{"id": "batch_towards", "zids": list(zids), "messages": ["put"], "flows": ["egress"],
             "key_exprs": [key_expr], "overwrite": {"express": False, "congestion_control": "block"}}]


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """`tcp/127.0.0.1:PORT` with a port that was free a moment ago (bound to 0, then closed)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


# ------------------------------------------------------------------ publishing

def declare_publisher(session: zenoh.Session, key_expr: str, block: bool = True, express: bool = True):
    """A publisher; block=True uses CongestionControl.BLOCK (state, commands, measurements:
    nothing is silently dropped). express=True sends each message without batching delay."""
    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
    return session.declare_publisher(key_expr, congestion_control=cc, express=express)


# ------------------------------------------------------------------ subscribing

class _Declared:
    """Owns one zenoh subscriber in `self._sub`: `close()` undeclares it once; a context manager."""

    _sub = None

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # the session may already be closed: nothing left to undeclare
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class BusSubscriber(_Declared):
    """Subscribe to `key_expr`, decode each payload with the schema, count what is rejected.

    Three modes:
    - push (`callback` given): decoded messages go to `callback(msg, key)`, called in a thread of
      zenoh's (keep it short, copy data); `direct=True` calls it in zenoh's own receiving thread
      (cheaper per message; the callback must not block), the default hops to a Python thread
      of zenoh's so a router-mode session never waits for the GIL.
    - queue (no callback, `pull=False`): decoded in zenoh's thread into a bounded FIFO read with
      `get(timeout)` / `drain()` (when it is full the oldest message is dropped, counted in
      `overflow`).
    - pull (`pull=True`): zenoh queues the raw samples in a FifoChannel of `capacity` samples;
      nothing runs in Python until the owner calls `poll()` / `poll_latest()` / `drain()` /
      `get()`, which decode on the CALLER's thread, in a batch (no GIL hand-off per message,
      zenoh's threads never take the GIL). Nothing is dropped: when the channel is full zenoh's
      receiving thread waits (back-pressure, as a BLOCK publisher does), so size `capacity` for
      the longest stall of the polling thread (the default, 2^20 samples, is minutes of any
      bus rate here; memory is only used while samples wait). `close()` discards what was not
      polled yet: poll once more before closing when everything counts (the recorder does).

    `expect` (a message class or tuple of classes) rejects other types. `n` bounds agent ids.
    Nothing raised escapes into zenoh: schema errors count in `rejected` (by SchemaError.reason
    in `rejected_by`, the last one in `last_error`), exceptions from `callback` in
    `callback_errors`. `received` counts decoded messages (all modes; in pull mode once polled).
    Use as a context manager or call `close()`.
    """

    PULL_CAPACITY = 1 << 20

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        callback: Callable[[Message, str], None] | None = None,
        *,
        expect: type | tuple[type, ...] | None = None,
        n: int | None = None,
        maxlen: int = 10000,
        direct: bool = False,
        pull: bool = False,
        capacity: int | None = None,
    ) -> None:
        if pull and callback is not None:
            raise ValueError("BusSubscriber: pull=True takes no callback (poll() returns the messages)")
        self.key_expr = key_expr
        self.n = n
        self.expect = expect
        self.pull = bool(pull)
        self.received = 0
        self.rejected = 0
        self.rejected_by: collections.Counter = collections.Counter()  # SchemaError.reason -> count
        self.overflow = 0
        self.callback_errors = 0
        self.last_error: str | None = None
        self._callback = callback
        self._queue: collections.deque = collections.deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        if self.pull:
            # raw samples wait in zenoh's channel; decoding happens in poll() on the owner's thread
            self._sub = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity or self.PULL_CAPACITY))
            self._try_recv = self._sub.try_recv
            return
        # direct=True runs the callback in zenoh's receiving thread (no extra thread hop and
        # wake-up per message: for leaf processes such as agents); the default hands each sample
        # to a Python thread of its own, so a router-mode session never waits for the GIL
        handler = zenoh.handlers.Callback(self._on_sample, indirect=not direct)
        self._sub = session.declare_subscriber(key_expr, handler)

    def _decode(self, sample) -> tuple[Message, str] | None:
        """(msg, key) of a PUT sample, or None (a DELETE, or rejected: counted)."""
        if sample.kind != zenoh.SampleKind.PUT:
            return None
        key = str(sample.key_expr)
        try:
            msg = decode(sample.payload.to_bytes(), self.n)
            if self.expect is not None and not isinstance(msg, self.expect):
                raise SchemaError(f"{type(msg).__name__}: unexpected message type on {key}", reason="type")
        except SchemaError as e:
            with self._cond:
                self.rejected += 1
                self.rejected_by[e.reason] += 1
                self.last_error = f"{key}: {e}"
            return None
        return msg, key

    # zenoh thread (push and queue modes)
    def _on_sample(self, sample) -> None:
        try:
            got = self._decode(sample)
            if got is None:
                return
            if self._callback is not None:
                with self._cond:
                    self.received += 1
                try:
                    self._callback(*got)
                except Exception as e:  # a consumer bug must not kill zenoh's thread
                    with self._cond:
                        self.callback_errors += 1
                        self.last_error = f"callback: {type(e).__name__}: {e}"
                return
            with self._cond:
                self.received += 1
                if len(self._queue) >= self._maxlen:
                    self._queue.popleft()
                    self.overflow += 1
                self._queue.append(got)
                self._cond.notify()
        except Exception as e:  # pragma: no cover - belt and braces
            self.last_error = f"internal: {type(e).__name__}: {e}"

    # owner's thread (pull mode)
    def _pull(self, out: list, limit: int | None) -> None:
        """Decode up to `limit` queued samples (None: all) into `out`; counts as they decode."""
        sub = self._sub
        if sub is None:
            return
        try_recv = self._try_recv
        k = 0
        while limit is None or k < limit:
            try:
                sample = try_recv()
            except Exception:  # undeclared / session closed meanwhile: nothing more to read
                return
            if sample is None:
                return
            k += 1
            got = self._decode(sample)
            if got is not None:
                self.received += 1
                out.append(got)

    def poll(self, limit: int | None = None) -> list[tuple[Message, str]]:
        """Pull mode: decode what zenoh has queued (at most `limit` samples), oldest first.

        -> [(msg, key)] of the valid ones; rejected payloads are counted, not returned. In the
        other modes: `drain()`. Never raises for bad payloads; after `close()` returns [].
        """
        if not self.pull:
            return self.drain()
        out: list[tuple[Message, str]] = []
        if self._queue:  # decoded by get() and not handed out yet
            out.extend(self._queue)
            self._queue.clear()
        self._pull(out, limit)
        return out

    def poll_latest(self) -> dict[str, Message]:
        """Pull mode: decode everything queued (every rejection counted) and keep the newest
        valid message per key (arrival order). -> {key: msg}"""
        latest: dict[str, Message] = {}
        for msg, key in self.poll():
            latest[key] = msg
        return latest

    def get(self, timeout: float | None = None) -> tuple[Message, str] | None:
        """Next (msg, key), waiting up to `timeout` s (None: forever); None on timeout."""
        if self.pull:
            deadline = None if timeout is None else time.monotonic() + timeout
            while True:
                if not self._queue:
                    got: list = []
                    self._pull(got, 64)
                    self._queue.extend(got)
                if self._queue:
                    return self._queue.popleft()
                if self._sub is None or (deadline is not None and time.monotonic() >= deadline):
                    return None
                time.sleep(0.001)
        with self._cond:
            if not self._queue:
                if timeout == 0:
                    return None
                self._cond.wait_for(lambda: self._queue, timeout)
            return self._queue.popleft() if self._queue else None

    def drain(self) -> list[tuple[Message, str]]:
        """Everything queued so far, oldest first (pull mode: = poll())."""
        if self.pull:
            return self.poll()
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
        return out

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Poll `predicate()` (e.g. on counters) until true or `timeout` s; returns its value."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)



# ------------------------------------------------------------------ liveliness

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


def declare_token(session: zenoh.Session, key_expr: str):
    """A liveliness token alive while the session (process) is; `undeclare()` to drop it."""
    return session.liveliness().declare_token(key_expr)


class LivelinessWatcher(_Declared):
    """Watch liveliness tokens matching `key_expr` (e.g. keys.alive_all(run)).

    on_put(key) / on_delete(key) are called in zenoh's thread (exceptions are swallowed and
    counted in `callback_errors`). `alive` is the current set of keys; history=True also
    reports tokens that existed before the watcher was declared.
    """

    def __init__(self, session: zenoh.Session, key_expr: str,
                 on_put: Callable[[str], None] | None = None,
                 on_delete: Callable[[str], None] | None = None,
                 history: bool = True) -> None:
        self.alive: set[str] = set()
        self.events: list[tuple[str, str, float]] = []  # (kind "put"/"delete", key, monotonic time)
        self.callback_errors = 0
        self._on_put, self._on_delete = on_put, on_delete
        self._cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=history)

    def _on_sample(self, sample) -> None:
        try:
            key = str(sample.key_expr)
            put = sample.kind == zenoh.SampleKind.PUT
            with self._cond:
                (self.alive.add if put else self.alive.discard)(key)
                self.events.append(("put" if put else "delete", key, time.monotonic()))
                self._cond.notify_all()
            cb = self._on_put if put else self._on_delete
            if cb is not None:
                cb(key)
        except Exception:
            self.callback_errors += 1

    def wait(self, predicate: Callable[[set[str]], bool], timeout: float) -> bool:
        """Block until predicate(alive) is true or timeout s passed; returns its value."""
        with self._cond:
            return bool(self._cond.wait_for(lambda: predicate(self.alive), timeout))



# ------------------------------------------------------------------ queryables

def serve(session: zenoh.Session, key_expr: str, payload: bytes | Callable[[], bytes]):
    """A queryable on `key_expr` replying `payload` (bytes, or a function returning bytes) with
    its own key (not the query's wildcard). Returns the zenoh Queryable (`undeclare()`)."""

    def on_query(query) -> None:
        try:
            body = payload() if callable(payload) else payload
            query.reply(key_expr, body)
        except Exception:
            pass  # never raise into zenoh; the querier times out

    return session.declare_queryable(key_expr, on_query)


def serve_formation(session: zenoh.Session, run_id: str, formation: Formation):
    """Serve `formation` on `sb/<run>/formation`."""
    return serve(session, keys.formation(run_id), formation.encode())


def query_formation(session: zenoh.Session, run_id: str, timeout: float = 5.0, n: int | None = None) -> Formation:
    """Ask the bus for the target formation; BusError if nobody answers a valid one in time."""
    key = keys.formation(run_id)
    deadline = time.monotonic() + timeout
    last = "no reply"
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise BusError(f"formation query {key}: {last} within {timeout:g} s")
        replies = session.get(key, timeout=min(remaining, 1.0))
        for reply in replies:
            ok = reply.ok
            if ok is None:
                last = "error reply"
                continue
            try:
                return Formation.decode(ok.payload.to_bytes(), n)
            except SchemaError as e:
                last = f"malformed reply ({e})"
        time.sleep(0.05)
