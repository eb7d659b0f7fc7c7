"""`swarm-bridge monitor --scenario S --zenoh-connect EP [--run-id ID] [--duration SIM_S] [--summary FILE]`

The formation monitor on its own (a ground station, a multi-host or field run): subscribes to
the agents' States and Events on the bus, computes the rehearsal's metrics on its sim-time grid,
publishes them on `sb/<run>/metrics` (so the recorder's .rrd reviews with `converged`), reports
agents whose liveliness token disappears, and at the end prints one JSON line
`{"monitor_summary": {...}}` (and writes it to --summary FILE). Prints `swarm-bridge monitor:
ready` once subscribed. Ends after --duration sim seconds from its first row, or on SIGINT /
SIGTERM (one stop path); exit 0 if the formation converged, 1 if not.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from swarm_bridge.cli_args import Parser, check_run_id, positive
from swarm_bridge.errors import UserError
from swarm_bridge.procs import stop_on_signals


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="swarm-bridge monitor", description="the formation monitor as a bus node")
    ap.add_argument("--scenario", required=True, help="scenario name or TOML path (the target formation)")
    ap.add_argument("--zenoh-connect", metavar="EP", action="append", default=[],
                    help="zenoh endpoint (router) to connect to, e.g. tcp/10.0.0.1:7447 (repeatable)")
    ap.add_argument("--zenoh-config", metavar="F", help="zenoh json5 config file (TLS, auth, ...)")
    ap.add_argument("--run-id", default="default", help="bus run id (key prefix sb/<run-id>/)")
    ap.add_argument("--airframe", default="rigid-body", choices=("rigid-body", "multirotor"),
                    help="multirotor: metrics in R^3 x S^1 (level-frame bearings), as rehearse")
    ap.add_argument("--grid-dt", type=positive(3600.0), default=0.1, help="sim seconds between metrics rows (default 0.1)")
    ap.add_argument("--duration", type=positive(), default=None,
                    help="stop after this many sim seconds from the first row (default: until SIGINT/SIGTERM)")
    ap.add_argument("--summary", metavar="FILE", help="also write the summary JSON to FILE")
    ap.add_argument("--status", metavar="FILE",
                    help="rewrite FILE (JSON, atomically) every 0.25 s: sim time, last row, agents alive, "
                         "each agent's newest State counters (for an operator's display or a test)")
    ap.add_argument("--table", action="store_true", help="a live table on stderr")
    return ap


def main(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    from controllers.scenario import load_scenario

    check_run_id(a.run_id)
    if not a.grid_dt > 0:
        raise UserError(f"--grid-dt {a.grid_dt!r}: must be > 0")
    if a.duration is not None and not a.duration > 0:
        raise UserError(f"--duration {a.duration!r}: must be > 0 sim seconds")
    if not (a.zenoh_connect or a.zenoh_config):
        raise UserError("no bus: give --zenoh-connect EP (the router) or --zenoh-config FILE")
    scenario = load_scenario(a.scenario)
    from swarm_bridge.bus.session import open_session, release
    from swarm_bridge.monitor import LiveTable
    from swarm_bridge.monitor_node import MONITOR_READY, BusMonitor

    with stop_on_signals() as stop:
        session = mon = None
        try:
            mode = "client" if a.zenoh_config is None else None
            session = open_session(mode, connect=a.zenoh_connect, config_file=a.zenoh_config, connect_timeout_s=10.0)
            mon = BusMonitor(session, a.run_id, scenario, grid_dt=a.grid_dt,
                             mode="r3s1" if a.airframe == "multirotor" else "se3")
            table = LiveTable(sys.stderr) if a.table else None
            print(MONITOR_READY, flush=True)
            next_status, alive_seen = 0.0, None
            while not stop.wait(0.02):
                mon.pump()
                alive = len(mon.agents_alive)
                if alive != alive_seen:  # the operator sees hosts come and go
                    print(f"swarm-bridge monitor: agents alive {alive}/{mon.n}", flush=True)
                    alive_seen = alive
                if a.status and time.monotonic() >= next_status:
                    write_status(a.status, mon)
                    next_status = time.monotonic() + 0.25
                if table is not None:
                    table.maybe_render(mon.core, mon.t_sim_clock)
                if a.duration is not None and mon.t_first_row is not None and mon.sim_elapsed() >= a.duration - 1e-9:
                    break
            t_end = time.monotonic() + 0.3  # what is in flight when the stop came
            while time.monotonic() < t_end:
                mon.pump()
                time.sleep(0.02)
            mon.close()
            if a.status:
                write_status(a.status, mon)
            summary = mon.summary()
            line = json.dumps({"monitor_summary": summary})
            print(line, flush=True)
            if a.summary:
                with open(a.summary, "w") as f:
                    f.write(json.dumps(summary, indent=1) + "\n")
            return 0 if summary.get("converged") else 1
        finally:
            if mon is not None:
                mon.close()
            release(session)


def write_status(path: str, mon) -> None:
    """The monitor's status as JSON in `path` (written to a temporary file, then renamed)."""
    import math
    import os

    row = mon.core.rows[-1] if mon.core.rows else None
    doc = {
        "t_sim_clock": mon.t_sim_clock if math.isfinite(mon.t_sim_clock) else None,
        "sim_elapsed": mon.sim_elapsed(), "rows": len(mon.core.rows),
        "bearing_error": row.bearing_error if row else None, "n_reporting": row.n_reporting if row else 0,
        "agents_alive": sorted(mon.agents_alive), "peer_lost_events": len(mon.peer_lost),
        "agents": {str(i): {"t_sim": st.t_sim, "seq": st.seq, "flags": st.flags, "stale": st.stale,
                            "setpoints_sent": st.setpoints_sent, "t_wall": st.t_wall}
                   for i, st in mon.feed.last_state.items()},
    }
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f)
    os.replace(tmp, path)
