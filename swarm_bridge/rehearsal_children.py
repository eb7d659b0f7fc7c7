"""The rehearsal's child processes: how they are started (`child_argv` with a parent-death watcher),
the lines they print when ready, and the figures read back from their logs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from swarm_bridge.errors import UserError


SITL_READY = "swarm-sitl: ready"
PX4_GNSS_READY = "px4-gnss: ready"  # sitl/px4_gnss.py, PX4 SIH's RTK receiver
RECORDER_READY = "swarm-bridge record: ready"


def agent_ready_line(i: int) -> str:
    return f"swarm-bridge agent {i}: ready"


# Children run in their own sessions (so a terminal's Ctrl-C reaches only the rehearsal, which
# stops them in order); if the rehearsal itself dies without its stop path (SIGKILL, crash), a
# watcher thread in each child sees its parent change and sends the child SIGTERM: its own clean
# stop path runs, nothing is orphaned.
_BOOT = """\
import os, signal, sys, threading, time
if os.environ.get("SWARM_BRIDGE_NICE"):
    os.nice(int(os.environ["SWARM_BRIDGE_NICE"]))
_parent = os.getppid()
def _watch_parent():
    while True:
        time.sleep(0.5)
        if os.getppid() != _parent:
            os.kill(os.getpid(), signal.SIGTERM)
            return
threading.Thread(target=_watch_parent, name="parent-watch", daemon=True).start()
from {module} import main
sys.exit(main(sys.argv[1:]))
"""


def child_argv(program: str, *args: str) -> list[str]:
    """argv running a console script's entry point with this interpreter (no PATH lookup), with a
    parent-death watcher (see _BOOT)."""
    modules = {"swarm-sitl": "sitl.cli", "swarm-bridge": "swarm_bridge.cli", "px4-gnss": "sitl.px4_gnss"}
    if program not in modules:
        raise ValueError(program)
    return [sys.executable, "-c", _BOOT.format(module=modules[program]), *args]


def _check_tcp_port_free(port: int, flag: str) -> None:
    """UserError unless 127.0.0.1:port (TCP) can be bound now (checked before any child starts)."""
    import socket

    if not 0 < port < 65536:
        raise UserError(f"{flag} {port}: port must be 1..65535")
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server binds: TIME_WAIT is free
    try:
        s.bind(("127.0.0.1", port))
    except OSError as e:
        raise UserError(f"{flag} {port}: cannot listen on 127.0.0.1:{port}: {e.strerror or e}") from None
    finally:
        s.close()


def _file_scheme(path: str) -> str:
    """`tls` when a zenoh config file sets TLS certificates, else `tcp` (the hub's endpoint)."""
    import zenoh

    try:
        tls = json.loads(zenoh.Config.from_file(path).get_json("transport/link/tls"))
    except Exception:
        return "tcp"
    return "tls" if tls.get("root_ca_certificate") or tls.get("listen_certificate") else "tcp"


def parse_sitl_stats(log_path: Path) -> dict[str, Any] | None:
    """The SITL's `--stats` JSON line (ticks, wall_s, sim_s, lag, max_behind_s, ...) from its log."""
    try:
        lines = Path(log_path).read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("{") and '"sim_s"' in line:
            try:
                return json.loads(line)
            except ValueError:
                continue
    return None


def sitl_figures(st: dict[str, Any] | None) -> dict[str, Any]:
    """The summary's SITL keys from its `--stats` (parse_sitl_stats); {} without them."""
    if not st:
        return {}
    wall, sim = st.get("wall_s"), st.get("sim_s")
    return {"sitl_effective_speedup": round(sim / wall, 4) if wall else None,
            "sitl_max_behind_s": st.get("max_behind_s"), "sitl_slipped_s": st.get("slipped_s")}


def parse_recorder_counts(log_path: Path) -> dict[str, Any] | None:
    """The recorder's counts from its exit line `{"recorder_summary": {...}}` in its log.

    -> {received, rejected, logged, lost} totals over message kinds, plus `<kind>_received` /
    `<kind>_logged` for state and metrics; None if the recorder printed no summary.
    """
    try:
        lines = Path(log_path).read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        start = line.find('{"recorder_summary"')
        if start < 0:
            continue
        try:
            doc = json.loads(line[start:])["recorder_summary"]
        except (ValueError, KeyError, TypeError):
            continue
        out: dict[str, Any] = {}
        for k in ("received", "rejected", "logged", "lost"):
            d = doc.get(k) or {}
            out[k] = int(sum(v for kind, v in d.items() if kind != "liveliness"))
        for kind in ("state", "metrics", "event"):
            for k in ("received", "logged"):
                if kind in (doc.get(k) or {}):
                    out[f"{kind}_{k}"] = int(doc[k][kind])
        return out
    return None
