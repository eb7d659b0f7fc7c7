"""`swarm-bridge router --listen ENDPOINT [--listen ...] [--connect ENDPOINT ...] [--config FILE] [--fast-lease]`

A router-mode Zenoh session (no zenohd is installable here): agents, the SITL world and the
recorder on other machines connect to it as clients. Scouting is off; it routes only between
the sessions that connect to its endpoints and the routers it is told to `--connect` to (a
companion computer's router linked to the ground station's; zenoh retries that link for as
long as the router runs, so either side may restart). SIGINT and SIGTERM stop it the same way; a port
already in use is one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import sys

from swarm_bridge.bus.session import batch_towards, open_session
from swarm_bridge.cli_args import Parser
from swarm_bridge.procs import stop_on_signals


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="swarm-bridge router", description=__doc__.split("\n\n")[1])
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default tcp/127.0.0.1:7447 "
                        "unless the config file has listen endpoints)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to link to, e.g. tcp/10.0.0.1:7447 (repeatable)")
    p.add_argument("--recorder-zid", action="append", default=[], metavar="HEX",
                   help="zenoh id of a recorder on this machine (its `record --zenoh-id`): what is forwarded "
                        "to it travels batched and reliable (repeatable)")
    p.add_argument("--config", metavar="FILE", help="zenoh json5 config (TLS, user/password auth, access control)")
    p.add_argument("--fast-lease", action="store_true", help="1 s transport lease: a hung client is dropped in ~1 s")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    listen = args.listen or ([] if args.config else ["tcp/127.0.0.1:7447"])
    session = None
    with stop_on_signals() as stop:
        try:
            overrides = {"qos/network": batch_towards(args.recorder_zid)} if args.recorder_zid else None
            session = open_session("router", listen=listen, connect=args.connect, config_file=args.config,
                                   fast_lease=args.fast_lease, overrides=overrides)
            where = ", ".join(listen) if listen else f"the endpoints of {args.config}"
            linked = f", linked to {', '.join(args.connect)}" if args.connect else ""
            print(f"swarm-bridge router: listening on {where}{linked}", flush=True)
            while not stop.wait(0.5):
                pass
            print("swarm-bridge router: stopping", file=sys.stderr, flush=True)
            return 0
        finally:
            if session is not None:
                session.close()
