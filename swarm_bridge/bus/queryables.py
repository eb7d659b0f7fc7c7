"""Queryables on the bus: `serve` a payload, and the run's formation (`serve_formation`,
`query_formation`).
"""

from __future__ import annotations

import time
from typing import Callable

import zenoh

from . import keys
from .schema import Formation, SchemaError
from .errors import BusError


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
