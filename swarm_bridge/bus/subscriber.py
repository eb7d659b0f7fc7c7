"""BusSubscriber: decodes every sample with the schema, counts what it rejects, and hands messages
to a callback, a bounded FIFO, or (pull=True) leaves raw samples in zenoh's channel for the owner
to poll and decode in a batch; it never raises into zenoh. `release` undeclares and closes.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Callable

import zenoh

from .batch_decode import decode_batch
from .schema import Message, SchemaError, decode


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
    `batch=True` (pull mode): each poll decodes what it pulled in one `decode_batch` call.
    `decoder(payload, n)`: decode with one message type's decoder instead of the schema's
    dispatch (e.g. `ShareColumns.decode`: the same checks, no arrays).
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
        batch: bool = False,
        decoder: Callable[[bytes, int | None], Message] | None = None,
    ) -> None:
        if pull and callback is not None:
            raise ValueError("BusSubscriber: pull=True takes no callback (poll() returns the messages)")
        if batch and decoder is not None:
            raise ValueError("BusSubscriber: batch=True decodes with batch_decode (no decoder)")
        self.key_expr = key_expr
        self.n = n
        self.expect = expect
        self.pull = bool(pull)
        # pull mode: decode what one poll pulled with batch_decode.decode_batch (same messages,
        # same rejections; cheaper per message for a reader of every message of a run)
        self.batch = bool(batch)
        # decoder(payload, n) instead of schema.decode: one message type's decode (its header
        # checked: another type is a "type" rejection), e.g. ShareColumns.decode
        self._decode_payload = decoder or decode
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
            msg = self._decode_payload(sample.payload.to_bytes(), self.n)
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
    def _take(self, limit: int | None) -> list:
        """Up to `limit` raw samples zenoh has queued (None: all)."""
        samples: list = []
        if self._sub is None:
            return samples
        try_recv = self._try_recv
        while limit is None or len(samples) < limit:
            try:
                sample = try_recv()
            except Exception:  # undeclared / session closed meanwhile: nothing more to read
                break
            if sample is None:
                break
            samples.append(sample)
        return samples

    def _pull(self, out: list, limit: int | None) -> None:
        """Decode up to `limit` queued samples (None: all) into `out`; counts as they decode."""
        samples = self._take(limit)
        if self.batch:
            self._decode_batch(samples, out)
            return
        for sample in samples:
            got = self._decode(sample)
            if got is not None:
                self.received += 1
                out.append(got)

    def _decode_batch(self, samples: list, out: list) -> None:
        """_decode of every PUT sample of `samples` in one decode_batch call, into `out`."""
        put = zenoh.SampleKind.PUT
        samples = [s for s in samples if s.kind == put]
        if not samples:
            return
        expect = self.expect
        keys = [str(s.key_expr) for s in samples]
        for got, key in zip(decode_batch([s.payload.to_bytes() for s in samples], self.n), keys):
            if not isinstance(got, SchemaError) and expect is not None and not isinstance(got, expect):
                got = SchemaError(f"{type(got).__name__}: unexpected message type on {key}", reason="type")
            if isinstance(got, SchemaError):
                with self._cond:
                    self.rejected += 1
                    self.rejected_by[got.reason] += 1
                    self.last_error = f"{key}: {got}"
                continue
            self.received += 1
            out.append((got, key))

    def poll(self, limit: int | None = None) -> list[tuple[Message, str]]:
        """Pull mode: decode what zenoh has queued (at most `limit` samples), oldest first.

        -> [(msg, key)] of the valid ones; rejected payloads are counted, not returned. In the
        other modes: `drain()`. Never raises for bad payloads; after `close()` returns [].
        """
        if not self.pull:
            return self.drain()
        if not self._queue and self._sub is not None and limit is None:
            # the common case of a poll every control tick: nothing queued (one call into zenoh)
            try:
                sample = self._try_recv()
            except Exception:
                return []
            if sample is None:
                return []
            got = self._decode(sample)
            out = [got] if got is not None else []
            self.received += len(out)
            self._pull(out, None)
            return out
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
