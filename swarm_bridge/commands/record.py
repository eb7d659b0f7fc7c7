"""`swarm-bridge record`: subscribe on the bus and record everything to rerun.

    swarm-bridge record [--rrd FILE] [--viewer] [--serve PORT] [--zenoh-connect EP ...]
                        [--zenoh-config F] [--run-id ID] [--scenario S] [--recording-id ID]
                        [--flush-period S] [--write-period S]

Sinks (several at once): an .rrd file, a spawned viewer (where a display exists), a gRPC server
on 127.0.0.1:PORT a viewer can connect to (`rerun rerun+http://127.0.0.1:PORT/proxy`).
Prints `swarm-bridge record: ready` once subscribed, and one JSON line
`{"recorder_summary": {...}}` at exit (received / rejected / logged per message kind).
The file is written every --write-period (2 s), live sinks every --flush-period (0.25 s).
SIGINT and SIGTERM: drain what is in flight, write everything, close the file properly, exit 0.
"""

from __future__ import annotations

import argparse

from swarm_bridge.cli_args import Parser, check_run_id, port, positive
from swarm_bridge.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="swarm-bridge record", description="record the bus to rerun")
    ap.add_argument("--rrd", metavar="FILE", help="write an .rrd recording")
    ap.add_argument("--viewer", action="store_true", help="spawn a rerun viewer (if a display exists)")
    ap.add_argument("--serve", metavar="PORT", type=port, help="serve the recording over gRPC on 127.0.0.1:PORT")
    ap.add_argument("--zenoh-connect", metavar="EP", action="append", default=[],
                    help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--zenoh-config", metavar="F", help="zenoh json5 config file (TLS, auth, ...)")
    ap.add_argument("--run-id", default="default", help="bus run id (key prefix sb/<run-id>/)")
    ap.add_argument("--scenario", metavar="S", help="scenario name or file (else asked on the bus)")
    ap.add_argument("--recording-id", metavar="ID", help="rerun recording id (default: the run id)")
    ap.add_argument("--zenoh-id", metavar="HEX", help="this session's zenoh id (a router's per-peer QoS rules name it)")
    ap.add_argument("--flush-period", type=positive(60.0), default=0.25, metavar="S",
                    help="seconds between writes to the live sinks, --viewer/--serve (grows when writing gets "
                         "expensive)")
    ap.add_argument("--write-period", type=positive(3600.0), default=2.0, metavar="S",
                    help="seconds between writes to the --rrd file (longer: fewer, larger chunks, a smaller file; "
                         "a SIGKILLed recorder loses at most this much)")
    return ap


def main(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    if a.serve is not None and not (0 < a.serve < 65536):
        raise UserError(f"--serve {a.serve}: port must be 1..65535")
    if a.flush_period <= 0:
        raise UserError("--flush-period must be > 0")
    if not a.write_period > 0:
        raise UserError("--write-period must be > 0")
    if not (a.rrd or a.viewer or a.serve is not None):
        raise UserError("no sink: give --rrd FILE, --viewer and/or --serve PORT")
    scenario = None
    if a.scenario:
        from controllers.scenario import load_scenario

        scenario = load_scenario(a.scenario)
    check_run_id(a.run_id)
    from swarm_bridge.recording.recorder import run_recorder

    return run_recorder(rrd=a.rrd, viewer=a.viewer, serve_port=a.serve, connect=a.zenoh_connect,
                        config_file=a.zenoh_config, run_id=a.run_id, scenario=scenario,
                        recording_id=a.recording_id, flush_period_s=a.flush_period, write_period_s=a.write_period,
                        zid=a.zenoh_id)
