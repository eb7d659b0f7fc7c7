"""An agent's bus port: its subscriptions, its Share/State/Event publishers, its liveliness token.

Share and State are streaming (DROP: a partitioned or stalled link never holds the control loop,
a newer one supersedes); Events are reliable, put off the loop. Only the camera, which starts a
tick, runs a callback in zenoh's receiving thread (direct: decode, copy, wake). Range, Clock and
the neighbours' Shares wait in zenoh's queues and are decoded on the agent's thread after each
tick's send (`drain`): no GIL hand-off per message, and none of that work on the
measurement -> setpoint path.

`Subscriptions` is one process's set of subscribers, one per key expression however many of the
process's agents want it (the Clock, a neighbour's Share two hosted agents both need): a message
is decoded once and handed to each agent that subscribed to its key at that agent's own drain,
and each agent's handler keeps only what is its own (swarm_bridge.agent.inbox). A neighbour's
Share is decoded without arrays (`ShareColumns`, the same checks) and digested once per process
(`ShareDigest`: sender checked against the key, R_j): each agent then cuts its one entry from it.
A lone agent has a set of its own.
"""

from __future__ import annotations

import threading
import time

from ..bus import keys
from ..bus.schema import Camera, Clock, Event, Level, Range, ShareColumns, State
from .inbox import Inbox, ShareDigest

__all__ = ["Subscriptions", "BusPort"]


class _Slot:
    """One agent's place at a shared subscriber: its handler and what it has not been handed yet."""

    __slots__ = ("handler", "pending")

    def __init__(self, handler) -> None:
        self.handler = handler
        self.pending: list = []


class _Shared:
    """One subscriber and a slot per agent that wants its key. A pull subscriber is decoded once
    for all of them (and `digest(msg, key)` run once per message: what every agent's handler
    reads of it, None to drop it); each agent is handed the messages at its own drain
    (`poll(slot)`), oldest first, exactly when it would poll a subscriber of its own."""

    def __init__(self, digest=None) -> None:
        self.sub = None
        self.digest = digest
        self.slots: list[_Slot] = []
        self.lock = threading.Lock()  # hosted agents in their start-up drain from their own threads

    def dispatch(self, msg, key: str) -> None:
        for s in self.slots:
            s.handler(msg, key)

    def poll(self, slot: _Slot) -> None:
        with self.lock:
            got = self.sub.poll()
            if got and self.digest is not None:
                digest = self.digest
                got = [(d, key) for d, key in ((digest(msg, key), key) for msg, key in got) if d is not None]
            if got and len(self.slots) > 1:
                for s in self.slots:
                    if s is not slot:
                        s.pending.extend(got)
            mine = slot.pending
            if mine:
                slot.pending = []
        if not (mine or got):
            return
        handler = slot.handler
        for msg, key in mine:
            handler(msg, key)
        for msg, key in got:
            handler(msg, key)


class Subscriptions:
    """One process's bus subscribers, shared by key between the agents it hosts."""

    def __init__(self, session, n: int) -> None:
        self.session = session
        self.n = n
        self._by_key: dict[str, _Shared] = {}

    def add(self, key: str, expect, handler, direct: bool = False, digest=None, decoder=None) -> tuple[_Shared, _Slot]:
        """Subscribe `handler(msg, key)` to `key`: a direct callback in zenoh's thread, or a pull
        queue decoded at the owner's `poll(slot)`. The first handler of a key declares it.
        expect: the message class; decoder: BusSubscriber's (e.g. ShareColumns.decode);
        digest(msg, key) (pull only): run once per message for every handler of the key, which
        gets its result (None: dropped)."""
        from ..bus.session import BusSubscriber

        s = self._by_key.get(key)
        if s is None:
            s = self._by_key[key] = _Shared(digest)
            if direct:
                s.sub = BusSubscriber(self.session, key, s.dispatch, expect=expect, n=self.n, direct=True)
            else:
                s.sub = BusSubscriber(self.session, key, expect=expect, n=self.n, pull=True, decoder=decoder)
        elif s.digest != digest:
            raise ValueError(f"Subscriptions: {key} is digested by {s.digest}, not {digest}")
        slot = _Slot(handler)
        s.slots.append(slot)
        return s, slot

    def remove(self, key: str, slot: _Slot) -> None:
        """The slot's agent stops; the last one of a key undeclares it."""
        s = self._by_key.get(key)
        if s is None:
            return
        s.slots = [x for x in s.slots if x is not slot]
        if not s.slots:
            del self._by_key[key]
            s.sub.close()

    def rejected(self, key: str) -> int:
        s = self._by_key.get(key)
        return s.sub.rejected if s is not None else 0

    def close(self) -> None:
        for s in self._by_key.values():
            s.sub.close()
        self._by_key.clear()


class BusPort:
    """Agent i's bus: `subscribe(inbox, ...)`, `drain()`, `put_share/put_state/event`, `close()`.

    session and subs are the process's (a host shares them among its agents); `owns_session`:
    close the session with the port (a lone agent)."""

    def __init__(self, run_id: str, i: int, session, subs: Subscriptions, owns_session: bool = False,
                 express: bool = True) -> None:
        from ..bus.offloop import ReliableSender, stream_publisher
        from ..bus.session import declare_publisher, declare_token

        self.run, self.i = run_id, i
        self.session, self.subs, self.owns_session = session, subs, owns_session
        self._mine: list[tuple[str, _Slot]] = []  # (key, slot) this agent registered
        self._pull: list[tuple[_Shared, _Slot]] = []
        self._pull_clock: list[tuple[_Shared, _Slot]] = []
        self.pubs = {"share": stream_publisher(session, keys.share(run_id, i), express=express),
                     "state": stream_publisher(session, keys.state(run_id, i), express=express),
                     "event": declare_publisher(session, keys.event(run_id, i))}
        self.reliable = ReliableSender(f"agent{i}-events")
        self.token = declare_token(session, keys.alive_agent(run_id, i))

    def _add(self, key: str, expect, handler, direct: bool = False, digest=None, decoder=None) -> tuple[_Shared, _Slot]:
        shared, slot = self.subs.add(key, expect, handler, direct, digest, decoder)
        self._mine.append((key, slot))
        return shared, slot

    def subscribe(self, inbox: Inbox, neighbours, peers=()) -> None:
        """Own camera (direct) and range, the Clock, the neighbours' Shares, the peers' States."""
        run, i = self.run, self.i
        self._add(keys.camera(run, i), Camera, inbox.on_camera, direct=True)
        self._pull_clock = [self._add(keys.clock(run), Clock, inbox.on_clock)]
        self._pull = self._pull_clock + [self._add(keys.range_(run, i), Range, inbox.on_range)]
        self._pull += [self._add(keys.share(run, j), ShareColumns, inbox.on_share, digest=ShareDigest.of,
                                 decoder=ShareColumns.decode)
                       for j in neighbours]
        self._pull += [self._add(keys.state(run, j), State, inbox.on_peer_state) for j in peers]

    @property
    def rejected(self) -> int:
        """Payloads rejected on this agent's subscriptions (shared ones count for each agent)."""
        return sum(self.subs.rejected(k) for k, _ in self._mine)

    def drain(self, clock_only: bool = False) -> None:
        """Decode what the pull subscribers queued (every payload validated, rejects counted) and
        hand each valid message, oldest first, to its handlers. clock_only: just the Clock (what
        the waits between ticks need to pace the slots; polling the empty queues is not free, and
        the control loop drains everything once per tick anyway)."""
        for shared, slot in (self._pull_clock if clock_only else self._pull):
            shared.poll(slot)

    def put_share(self, payload: bytes) -> None:
        try:
            self.pubs["share"].put(payload)
        except Exception:
            pass

    def put_state(self, payload: bytes) -> None:
        try:
            self.pubs["state"].put(payload)
        except Exception:
            pass

    def event(self, t_sim: float, code: int, text: str, level: int = Level.INFO) -> None:
        if self.reliable is not None and "event" in self.pubs:
            self.reliable.put(self.pubs["event"], Event(self.i, t_sim, int(level), int(code), text, time.time()).encode())

    def close(self) -> None:
        """The last events reach the bus first; then subscriptions, publishers, token, session."""
        if self.reliable is not None:
            self.reliable.close(timeout=2.0)
            self.reliable = None
        for key, slot in self._mine:
            self.subs.remove(key, slot)
        self._mine, self._pull, self._pull_clock = [], [], []
        from ..bus.session import release

        release(*self.pubs.values(), self.token, self.session if self.owns_session else None)
        self.pubs, self.token, self.session = {}, None, None
