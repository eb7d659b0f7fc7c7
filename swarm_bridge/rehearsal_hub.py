"""The rehearsal process's own bus: `Hub`, an in-process router-mode zenoh session on a free
`tcp/127.0.0.1` (or `tls/`) port that every child connects to as a client, with the rehearsal's
subscriptions (States, Events, the Clock), its publishers (Metrics rows, its own Events) and,
with bus security, the run's credentials.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Iterator

from swarm_bridge import procs
from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S

from .rehearsal_children import _file_scheme
from .realtime import HUB_STAGE, pipeline_priority, realtime_threads
from .rehearsal_config import RehearsalConfig, RehearsalError


@contextlib.contextmanager
def _zenoh_runtime(spec: str | None):
    """ZENOH_RUNTIME=spec while zenoh starts its runtime pools in this process (read once, at
    the first session), then the environment as it was, so children do not inherit it. An
    existing ZENOH_RUNTIME is left alone."""
    if spec is None or "ZENOH_RUNTIME" in os.environ:
        yield
        return
    os.environ["ZENOH_RUNTIME"] = spec
    try:
        yield
    finally:
        os.environ.pop("ZENOH_RUNTIME", None)


class Hub:
    """One run's router session. `open()` binds it (creating the run's credentials first with
    bus security); `poll()` yields what its subscriptions decoded; `close()` never raises.

    roles: the bus roles the run's credentials are made for (bus_auth other than "none");
    host_zids: the zenoh ids of the processes hosting several agents (the hub batches towards
    them, DROP kept: `batch_towards`)."""

    def __init__(self, cfg: RehearsalConfig, run_id: str, run_dir: Path, n: int, roles: list[str],
                 host_zids: list[str] = ()):
        self.cfg = cfg
        self.host_zids = list(host_zids)
        self.run_id = run_id
        self.run_dir = run_dir
        self.n = n
        self.roles = roles
        self.session = None
        self.endpoint: str | None = None
        self.creds = None  # RunCredentials of this run's bus (None: bus_auth "none")
        self.recorder_zid: str | None = None  # its zenoh id, named by the hub's batching rule
        self._subs: list = []
        self._pub_metrics = None
        self._pub_event = None
        self._rejected_closed = 0  # schema rejections of subscribers already closed

    def open(self) -> None:
        from swarm_bridge.bus.session import (BusError, BusSubscriber, batch_towards, declare_publisher, make_zid,
                                              open_session)

        overrides = {}
        run_keys = f"{keys.prefix(self.run_id)}/**"
        rules = []
        if self.cfg.record and self.cfg.recorder_batched:
            self.recorder_zid = make_zid()
            rules += batch_towards([self.recorder_zid], run_keys)
        if self.host_zids:
            rules += batch_towards(self.host_zids, run_keys, block=False, rule_id="batch_towards_hosts")
        if rules:
            overrides["qos/network"] = rules
        scheme = "tcp"
        if self.cfg.bus_auth != "none":
            from swarm_bridge.bus import security

            self.creds = security.RunCredentials.make(self.run_dir / "bus", self.run_id, self.roles,
                                                      auth=self.cfg.bus_auth)
            overrides.update(security.router_overrides(self.creds))
            scheme = self.creds.scheme
        elif self.cfg.zenoh_config is not None:
            scheme = _file_scheme(self.cfg.zenoh_config)
        last: Exception | None = None
        # the router's threads real-time with the rest of the latency path; the monitor not
        rt_priority = pipeline_priority(self.cfg.rt_priority, HUB_STAGE)
        with _zenoh_runtime(self.cfg.hub_zenoh_runtime), realtime_threads(rt_priority, "swarm-bridge rehearse"):
            for _ in range(5):
                ep = scheme + procs.free_tcp_endpoint()[3:]
                try:
                    self.session = open_session(mode="router", listen=[ep], config_file=self.cfg.zenoh_config,
                                                fast_lease=True, overrides=overrides)
                    self.endpoint = ep
                    break
                except BusError as e:  # the port was taken between probe and bind: try another
                    last = e
        if self.session is None:
            raise RehearsalError(f"cannot open the zenoh hub: {last}")
        # pull mode: zenoh queues the raw samples; the monitor loop decodes them in batches, so
        # the router's threads never wait for the GIL and no Python thread wakes up per message
        for key in (keys.all_agents(self.run_id, "state"), keys.all_agents(self.run_id, "event"),
                    keys.source_event(self.run_id, "*"), keys.clock(self.run_id)):
            self._subs.append(BusSubscriber(self.session, key, n=self.n, pull=True))
        self._pub_metrics = declare_publisher(self.session, keys.metrics(self.run_id))
        self._pub_event = declare_publisher(self.session, keys.source_event(self.run_id, "rehearsal"))

    def poll(self) -> Iterator[tuple[object, str]]:
        """(decoded message, key) of everything that arrived since the last poll."""
        for sub in self._subs:
            yield from sub.poll()

    def emit(self, level: int, code: int, text: str, t_sim: float) -> None:
        """Publish a rehearsal Event (source -2); nothing before the hub is open."""
        if self._pub_event is None:
            return
        try:
            self._pub_event.put(S.Event(S.SOURCE_REHEARSAL, t_sim, int(level), int(code), text, time.time()).encode())
        except Exception:
            pass

    def publish_metrics(self, payload: bytes) -> None:
        try:
            self._pub_metrics.put(payload)
        except Exception:
            pass

    @property
    def rejected(self) -> int:
        """Malformed payloads the subscriptions dropped (counted, never raised)."""
        return self._rejected_closed + sum(s.rejected for s in self._subs)

    def close(self) -> None:
        from swarm_bridge.bus.session import release

        self._rejected_closed = self.rejected
        for s in self._subs:
            s.close()
        self._subs.clear()
        release(self.session)  # never raises: teardown reaches the end
        self.session = None
