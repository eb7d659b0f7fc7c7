"""Liveliness on the bus: `declare_token` and `LivelinessWatcher` (the set of keys alive now).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import zenoh

from .subscriber import _Declared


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
