"""Bus puts that never stall the loop that calls them.

Two kinds of traffic leave a real-time loop (the SITL's vehicle loop, an agent's control loop):

- streaming data (Camera, Range, Share, State, Clock): a newer message supersedes an older one.
  Published with `CongestionControl.DROP` (`stream_publisher`): when a link cannot take it (a
  partitioned host, a stalled router), zenoh drops it after `wait_before_drop` instead of
  holding the caller, and so does every router that forwards it, so one congested egress does
  not stall the ingress feeding the other hosts.
- what must arrive (Events: the record of what happened): `CongestionControl.BLOCK`, but put
  from a `ReliableSender` thread, so a blocked put waits there, not in the loop. The queue is
  bounded; past it the oldest entry goes and is counted in `overflow` (the loop never waits).
"""

from __future__ import annotations

import collections
import threading

__all__ = ["stream_publisher", "ReliableSender"]


def stream_publisher(session, key_expr: str, express: bool = True):
    """A DROP publisher for streaming data (see the module docstring)."""
    from swarm_bridge.bus.session import declare_publisher

    return declare_publisher(session, key_expr, block=False, express=express)


class ReliableSender:
    """A thread doing reliable puts for a loop that must not wait: `put(pub, payload)` queues
    and returns at once. `close(timeout)` sends what is queued (up to `timeout` s), then stops.

    Counters: `sent`, `errors` (a put raised: session closed), `overflow` (queue full: oldest
    dropped)."""

    def __init__(self, name: str = "bus-reliable", maxlen: int = 4096):
        self._q: collections.deque = collections.deque()
        self._maxlen = int(maxlen)
        self._cond = threading.Condition()
        self._closing = False
        self.sent = 0
        self.errors = 0
        self.overflow = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, publisher, payload: bytes) -> None:
        with self._cond:
            if self._closing:
                return
            if len(self._q) >= self._maxlen:
                self._q.popleft()
                self.overflow += 1
            self._q.append((publisher, payload))
            self._cond.notify()

    @property
    def pending(self) -> int:
        return len(self._q)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._q and not self._closing:
                    self._cond.wait()
                if not self._q:
                    return
                pub, payload = self._q.popleft()
            try:
                pub.put(payload)
                self.sent += 1
            except Exception as e:  # a closed session: count, never raise into the loop
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"

    def flush(self, timeout: float) -> bool:
        """Wait up to `timeout` s for the queue to empty; True if it did."""
        import time

        deadline = time.monotonic() + timeout
        while self._q and time.monotonic() < deadline:
            time.sleep(0.002)
        return not self._q

    def close(self, timeout: float = 2.0) -> None:
        """Send what is queued (for up to `timeout` s), then end the thread. Idempotent."""
        self.flush(timeout)
        with self._cond:
            self._closing = True
            self._q.clear()
            self._cond.notify()
        self._thread.join(timeout=max(timeout, 0.1))
