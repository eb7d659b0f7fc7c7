"""Several agents in one process (a large rehearsal): one bus session, one loop, shared wake-ups.

Each hosted agent is still its own `Agent`: its own vehicle link, its own measurements (its own
Camera and Range keys; a neighbour's Share only through the bus), its own Share, State, Events and
liveliness token, and the same code: its lifecycle runs in a thread of its own (the start-up
phases block on their vehicle), and once it reaches its control loop the host's loop runs its
`step()` whenever a camera message woke it or its `next_deadline()` has come, exactly as a lone
agent's `run_alone` does. What the agents share is the process: the zenoh session, one
subscriber per key expression (the Clock, a Share several of them need; each handler keeps only
its agent's messages), and one wake-up pipe, so a camera message wakes the process once.

    with AgentHost(options, zenoh_connect=[...]) as host:
        codes = host.run()        # {agent id: exit code}; host.request_stop() ends it
"""

from __future__ import annotations

import gc
import math
import select
import threading
import time
from dataclasses import dataclass, field

from .bus_port import Subscriptions
from .controller import EXIT_FAILED, EXIT_HEARTBEAT_LOST, EXIT_OK, Agent, AgentOptions, Scoped, Waker, open_vehicle_link

__all__ = ["AgentHost", "host_exit_code"]


def host_exit_code(codes: dict[int, int | None]) -> int:
    """The process's exit code: 0 if every agent's is, 3 if any lost its vehicle, else 1."""
    vals = [c if c is not None else EXIT_FAILED for c in codes.values()]
    if all(c == EXIT_OK for c in vals):
        return EXIT_OK
    return EXIT_HEARTBEAT_LOST if EXIT_HEARTBEAT_LOST in vals else EXIT_FAILED


@dataclass(eq=False)
class _InLoop:
    """An agent in the host's control loop: its next deadline, and how it left the loop."""

    agent: Agent
    deadline: float = -math.inf
    error: BaseException | None = None
    done: threading.Event = field(default_factory=threading.Event)


class AgentHost(Scoped):
    """k agents in one process. options: one AgentOptions per agent (same scenario and run id);
    links: {agent id: Link} to use instead of opening `mavlink_url` (tests); zenoh_id: the
    session's zenoh id (a router's per-peer QoS rules name it)."""

    MAX_WAIT_S = 0.05  # the loop also looks for agents entering or leaving it this often

    def __init__(self, options: list[AgentOptions], zenoh_connect=(), zenoh_config: str | None = None,
                 links: dict | None = None, zenoh_id: str | None = None) -> None:
        if not options:
            raise ValueError("AgentHost: no agents")
        ids = [o.agent_id for o in options]
        if len(set(ids)) != len(ids):
            raise ValueError(f"AgentHost: agent ids repeat: {ids}")
        self.zenoh_connect, self.zenoh_config, self.zenoh_id = list(zenoh_connect), zenoh_config, zenoh_id
        self.waker = Waker()
        self.session = None
        self.subs: Subscriptions | None = None
        links = links or {}
        self.agents = [Agent(o, link=links.get(o.agent_id), host=self) for o in options]
        self._lock = threading.Lock()
        self._loop: list[_InLoop] = []
        self._stop = threading.Event()
        self.codes: dict[int, int | None] = {}
        self._frozen = False

    def start(self) -> None:
        """Every agent's vehicle link (a bad URL fails first), one bus session for all, then
        each agent's bus port."""
        from ..bus.session import open_session

        for a in self.agents:
            if a.link is None:
                a.link = open_vehicle_link(a.opts, a.flying)
                a._own_link = True
        mode = "client" if self.zenoh_connect and self.zenoh_config is None else None
        self.session = open_session(mode=mode, connect=self.zenoh_connect, config_file=self.zenoh_config,
                                    connect_timeout_s=10.0 if mode == "client" else None, zid=self.zenoh_id)
        self.subs = Subscriptions(self.session, self.agents[0].opts.scenario.n)
        for a in self.agents:
            a.start()

    def request_stop(self) -> None:
        """Every agent stops through its own stop path (signal handlers call this)."""
        self._stop.set()
        for a in self.agents:
            a.request_stop()
        self.waker.set()

    # an agent's thread, from Agent._control_loop
    def freeze_once(self) -> None:
        """The first agent to reach its control loop collects and freezes the process's objects;
        the others skip it. A full collection holds the GIL (hundreds of ms for a host of 25 on a
        loaded machine): one per agent would stall the agents already in control once each time,
        long enough for STALE edges."""
        with self._lock:
            if self._frozen:
                return
            self._frozen = True
        gc.collect()
        gc.freeze()

    def control(self, agent: Agent) -> None:
        """Hand `agent` to the host's loop; returns (or raises) when it leaves the loop the way
        `run_alone` would: Stopped, HeartbeatLost, a link or flight failure from its step()."""
        entry = _InLoop(agent)
        with self._lock:
            self._loop.append(entry)
        self.waker.set()
        entry.done.wait()
        if entry.error is not None:
            raise entry.error

    def run(self) -> dict[int, int | None]:
        """Every agent's lifecycle in a thread, their control loops here. -> {id: exit code}."""
        threads = [threading.Thread(target=self._run_agent, args=(a,), name=f"agent{a.i}", daemon=True)
                   for a in self.agents]
        for t in threads:
            t.start()
        try:
            while any(t.is_alive() for t in threads):
                self._service()
        finally:
            self.request_stop()
            with self._lock:
                left, self._loop = self._loop, []
            for e in left:  # the loop ended under them (an exception here): they stop as if asked
                from .lifecycle import Stopped

                e.error = Stopped()
                e.done.set()
            for t in threads:
                t.join(10.0)
        return dict(self.codes)

    def _run_agent(self, agent: Agent) -> None:
        """One agent's lifecycle. A start-up failure (before its control loop ran) stops the
        host, so that whoever started it can start it again; a later one leaves the others."""
        code = None
        try:
            code = agent.run()
        finally:
            self.codes[agent.i] = code
            if code != EXIT_OK and not agent.ready and not self._stop.is_set():
                self.request_stop()
            self.waker.set()

    def _service(self) -> None:
        """One round: step every agent in the loop that a camera woke or whose deadline came,
        then wait for the earliest deadline or a wake-up."""
        with self._lock:
            loop = list(self._loop)
        now = time.monotonic()
        for e in loop:
            a = e.agent
            if not (a.woken or now >= e.deadline):
                continue
            try:
                a.step()
                e.deadline = a.next_deadline()
            except BaseException as exc:  # the agent leaves the loop; its thread handles it
                e.error = exc
                with self._lock:
                    self._loop.remove(e)
                e.done.set()
        wait_s = self.MAX_WAIT_S
        if loop:
            wait_s = min(wait_s, min(e.deadline for e in loop) - time.monotonic())
        if wait_s > 0:
            try:
                select.select([self.waker.fileno()], [], [], wait_s)
            except (InterruptedError, ValueError):
                pass
        self.waker.clear()

    def close(self) -> None:
        """Each agent's teardown (hold setpoints, final State, its bus port), then the session."""
        try:
            for a in self.agents:
                try:
                    a.close()
                except Exception:
                    pass
        finally:
            if self.subs is not None:
                self.subs.close()
                self.subs = None
            from ..bus.session import release

            release(self.session)
            self.session = None
            self.waker.close()
