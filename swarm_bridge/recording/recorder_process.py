"""The recorder process: opens the zenoh session and the rerun sinks, subscribes, decodes in
batches on its main thread, flushes on a period; SIGINT and SIGTERM share one stop path that
drains, flushes, logs the summary and closes every sink.
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

import rerun as rr

from swarm_bridge.bus import schema as S

from . import layout as L

if TYPE_CHECKING:
    from .recorder import RecorderCore

# The main loop's wait between drains of the subscribers. Each drain decodes what each subscriber
# holds in one batch (bus/batch_decode.py), which costs less per message the more it holds
# (tests/bench/bench_decode_batch.py): at 100 vehicles 50 ms gathers ~150 cameras and ~150
# Shares. Nothing waits on the recorder; its file is written every write period.
DRAIN_PERIOD_S = 0.05


# ---------------------------------------------------------------- the process

class _Stop:
    """SIGINT and SIGTERM share one stop path: they set this flag; the main loop exits."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None

    def __call__(self, signum, frame) -> None:
        self.signal = signum
        self.event.set()


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("darwin", "win32")


def open_recording(rrd: str | None, viewer: bool, serve_port: int | None, recording_id: str,
                   write_period_s: float = 2.0, flush_period_s: float = 0.25, blueprint: Any = None
                   ) -> tuple[list[tuple[rr.RecordingStream, float]], list[str]]:
    """The recording's outputs, (RecordingStream, period_s) each, and notes for the user.

    The .rrd file gets its own stream written every write_period_s (few large chunks: a small
    file); the live sinks (spawned viewer, gRPC server) share one written every flush_period_s.
    Both carry the same application and recording id, so they are the same recording."""
    from swarm_bridge.errors import UserError

    blueprint = L.blueprint() if blueprint is None else blueprint
    live: list[Any] = []
    notes: list[str] = []
    if rrd:
        d = os.path.dirname(os.path.abspath(rrd))
        if not os.path.isdir(d):
            raise UserError(f"--rrd {rrd}: directory {d} does not exist")
    if serve_port is not None:
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:  # rerun only logs a bind failure
            try:
                probe.bind(("127.0.0.1", int(serve_port)))
            except OSError as e:
                raise UserError(f"--serve {serve_port}: cannot listen on 127.0.0.1:{serve_port}: {e.strerror}") from None
        try:
            srv = rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(serve_port))
        except Exception as e:
            raise UserError(f"--serve {serve_port}: cannot start the gRPC server: {' '.join(str(e).split())}") from None
        live.append(srv)
        notes.append(f"serving gRPC at {getattr(srv, 'uri', f'rerun+http://127.0.0.1:{serve_port}/proxy')}")
    live_rec = rr.RecordingStream(L.APP_ID, recording_id=recording_id) if (live or viewer) else None
    if viewer:
        if has_display():
            from swarm_bridge.procs import free_tcp_port

            port = free_tcp_port()
            try:
                rr.spawn(port=port, connect=False, recording=live_rec)
            except Exception as e:  # no GPU / broken display: keep recording to the other sinks
                notes.append(f"viewer failed to start ({' '.join(str(e).split())[:120]}): --viewer ignored")
            else:
                live.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
                notes.append(f"viewer spawned on port {port}")
        else:
            notes.append("no display: --viewer ignored (use --serve PORT and connect a viewer, or --rrd)")
    outputs: list[tuple[rr.RecordingStream, float]] = []
    if rrd:
        file_rec = rr.RecordingStream(L.APP_ID, recording_id=recording_id)
        # no footer while streaming: rerun keeps the footer's per-chunk manifest in memory until
        # the sink closes (MB per minute, for ever); finalize_rrd adds it after a clean stop
        file_rec.set_sinks(rr.FileSink(rrd, write_footer=False), default_blueprint=blueprint)
        outputs.append((file_rec, float(write_period_s)))
    if live:
        live_rec.set_sinks(*live, default_blueprint=blueprint)
        outputs.append((live_rec, float(flush_period_s)))
    if not outputs:
        raise UserError("no usable sink: " + "; ".join(notes) if notes else "no sink: give --rrd FILE, --viewer and/or --serve PORT")
    return outputs, notes


def run_recorder(*, rrd: str | None = None, viewer: bool = False, serve_port: int | None = None,
                 connect: list[str] | None = None, config_file: str | None = None, run_id: str = "default",
                 scenario: Any = None, recording_id: str | None = None, flush_period_s: float = 0.25,
                 write_period_s: float = 2.0,
                 formation_timeout_s: float = 30.0, drain_quiet_s: float = 0.2, drain_max_s: float = 2.0,
                 zid: str | None = None, out=sys.stdout, err=sys.stderr) -> int:
    """The `swarm-bridge record` process. Returns the exit code (0 after a signal)."""

    from swarm_bridge.bus import keys, session as bus

    keys.check_run_id(run_id)
    formation = S.Formation.from_scenario(scenario) if scenario is not None else None
    meta = {"tolerance": float(scenario.sim.tolerance)} if scenario is not None else {}
    meta["run_id"] = run_id
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        p_start = scenario.initial_state()[0] if scenario is not None else None
        outputs, notes = open_recording(rrd, viewer, serve_port, recording_id or run_id,
                                        write_period_s=write_period_s, flush_period_s=flush_period_s,
                                        blueprint=L.blueprint(p_start=p_start))
    except BaseException:
        for s, h in old.items():
            signal.signal(s, h)
        raise
    for note in notes:
        print(f"swarm-bridge record: {note}", file=err, flush=True)
    from .recorder import _EXPECT, RecorderCore  # recorder re-exports this module: import it late

    core = RecorderCore(formation=formation, meta=meta, outputs=outputs)
    inbox: collections.deque = collections.deque()
    subs: list[tuple[str, bus.BusSubscriber]] = []
    sess = None
    token = watcher = None
    code = 0
    try:
        # client of the hub (router) when given endpoints, like the agents and the SITL; a config
        # file decides for itself
        mode = "client" if connect and config_file is None else None
        sess = bus.open_session(mode=mode, connect=list(connect or []), config_file=config_file,
                                connect_timeout_s=10.0 if mode == "client" else None, zid=zid)
        n = formation.n if formation is not None else None
        topics = [("state", keys.all_agents(run_id, "state")), ("camera", keys.all_agents(run_id, "camera")),
                  ("share", keys.all_agents(run_id, "share")), ("event", keys.all_agents(run_id, "event")),
                  ("event", keys.source_event(run_id, "*")), ("metrics", keys.metrics(run_id))]
        for kind, key in topics:
            # pull mode: zenoh queues raw samples, the main loop decodes them in batches (no GIL
            # hand-off per message; zenoh's threads never wait for Python)
            subs.append((kind, bus.BusSubscriber(sess, key, expect=_EXPECT[kind], n=n, pull=True, batch=True)))
        watcher = bus.LivelinessWatcher(
            sess, keys.alive_all(run_id),
            on_put=lambda key: inbox.append(("alive", (key, True, time.time()))),
            on_delete=lambda key: inbox.append(("alive", (key, False, time.time()))))
        token = bus.declare_token(sess, keys.alive_recorder(run_id))
        core.note(f"STARTED: recorder run {run_id} pid {os.getpid()}")
        print("swarm-bridge record: ready", file=out, flush=True)

        def ask_formation() -> None:
            def on_reply(reply) -> None:
                try:
                    ok = reply.ok
                    if ok is not None:
                        inbox.append(("formation", ok.payload.to_bytes()))
                except Exception:
                    pass
            try:
                sess.get(keys.formation(run_id), on_reply, timeout=2.0)
            except Exception:
                pass

        next_query = time.monotonic() if formation is None else math.inf
        query_deadline = time.monotonic() + formation_timeout_s
        next_flush = time.monotonic() + flush_period_s
        period = flush_period_s
        while not stop.event.is_set():
            now = time.monotonic()
            if core.formation is None and now >= next_query and now < query_deadline:
                ask_formation()
                next_query = now + 2.0
            _drain(inbox, core, subs)
            if time.monotonic() >= next_flush:
                t0 = time.perf_counter()
                core.flush(force=False)
                cost = time.perf_counter() - t0
                # flushing costs per call, not per row: flush less often when it gets expensive
                period = max(flush_period_s, 4.0 * cost)
                next_flush = time.monotonic() + period
            stop.event.wait(DRAIN_PERIOD_S)
        # in flight: keep draining until quiet (publishers may still be sending when we're told to stop)
        t_end = time.monotonic() + drain_max_s
        quiet_since = time.monotonic()
        while time.monotonic() < t_end and time.monotonic() - quiet_since < drain_quiet_s:
            if _drain(inbox, core, subs):
                quiet_since = time.monotonic()
            time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    except Exception as e:
        from swarm_bridge.errors import UserError

        if isinstance(e, UserError):
            print(f"swarm-bridge record: error: {e}", file=err, flush=True)
            code = 2
        else:
            raise
    finally:
        # the one stop path: everything queued into the core (undeclaring a pull subscriber
        # discards what it still holds, so poll first), no new input, one last write, close
        _drain(inbox, core, subs)
        for _, s in subs:
            s.close()
        if watcher is not None:
            watcher.close()
        _drain(inbox, core, subs)
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass
        received = collections.Counter()
        rejected = collections.Counter()
        for kind, s in subs:
            received[kind] += s.received + s.rejected
            rejected[kind] += s.rejected
        core.note(f"STOPPED: recorder ({'signal ' + str(stop.signal) if stop.signal else 'exit'})")
        write_error = None
        try:
            core.flush()
        except Exception as e:  # still close the sinks and report (what was not written counts as lost)
            write_error = f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"
        summary = core.summary(received, rejected)
        summary["callback_errors"] = int(sum(s.callback_errors for _, s in subs))
        summary["file"] = rrd
        if write_error:
            summary["write_error"] = write_error
        try:
            core.log_summary(summary)
            for r, _ in outputs:
                r.flush(timeout_sec=10.0)
        except Exception:
            pass
        for r, _ in outputs:
            r.disconnect()
        if sess is not None:
            try:
                sess.close()
            except Exception:
                pass
        if rrd and write_error is None:
            from .finalize import finalize_rrd

            problem = finalize_rrd(rrd)
            summary["footer"] = problem is None
            if problem:
                print(f"swarm-bridge record: {problem}", file=err, flush=True)
        for s, h in old.items():
            signal.signal(s, h)
        print(json.dumps({"recorder_summary": summary}), file=out, flush=True)
    return code


def _drain(inbox: collections.deque, core: "RecorderCore", subs) -> int:
    """Decode what the subscribers hold and move it, and what zenoh's threads queued (liveliness,
    formation replies), into the core. Returns how many items."""
    k = 0
    on_message = core.on_message
    for kind, sub in subs:
        for msg, _key in sub.poll():
            on_message(kind, msg)
            k += 1
    while True:
        try:
            kind, item = inbox.popleft()
        except IndexError:
            return k
        k += 1
        if kind == "alive":
            key, alive, tw = item
            core.on_liveliness(key, alive, tw)
            core.received["liveliness"] += 1
        elif kind == "formation":
            try:
                form = S.Formation.decode(item)
            except S.SchemaError as e:
                core.note(f"REJECTED_PAYLOAD: formation reply: {e}", "WARN")
                continue
            if core.formation is None:
                core.set_formation(form)
                for _, s in subs:
                    s.n = form.n
                core.note(f"formation {form.name!r} n={form.n} received")
        else:
            core.on_message(kind, item)
