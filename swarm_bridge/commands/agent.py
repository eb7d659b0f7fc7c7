"""`swarm-bridge agent`: one vehicle's controller process (runs on its companion computer).

    swarm-bridge agent --scenario S --id I --mavlink URL [--zenoh-connect EP ...] [--zenoh-config F]
        [--run-id ID] [--mode rigid-body|multirotor] [--signing-key-file F | --vehicle-key-file F] [--arm] [--law L]
        [--flight] [--origin LAT,LON,ALT]
    swarm-bridge agent --scenario S --ids 0-9 --mavlink URL0 ... --mavlink URL9 [...]

--ids hosts several agents in one process (a large rehearsal; swarm_bridge.agent.host): each is
its own agent (own link, measurements, Share, State), on one bus session and one loop. IDS is a
list of ids and ranges (`0-9`, `0,2,5-7`); --mavlink is given once per id, in the order of IDS.

Exit codes: 0 after SIGINT/SIGTERM (hold setpoints sent, closed cleanly); 3 when the vehicle's
HEARTBEAT was lost (reported on the bus first); 1 when the vehicle refused the mode or arming;
2 for bad input (one line on stderr). A whole flight (--flight or [mission] takeoff = true,
swarm_bridge.flight) exits 0 once landed and disarmed after SIGINT/SIGTERM, 1 if the vehicle failed.
A host of several agents exits 0 if every agent does, 3 if any lost its vehicle, else 1.
"""

from __future__ import annotations

import argparse

from controllers.agent_law import AGENT_LAWS
from controllers.scenario import load_scenario

from ..cli_args import Parser, check_run_id, integer, parse_origin, positive
from ..errors import UserError
from ..procs import stop_on_signals
from ..realtime import PRIORITY_RANGE, realtime


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="swarm-bridge agent", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", required=True, help="built-in scenario name or TOML path (same as every agent)")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", type=integer(0, 253), dest="agent_id", help="this agent's id (0-based)")
    who.add_argument("--ids", type=id_list, metavar="IDS",
                     help="host several agents in this process: ids and ranges, e.g. 0-9 or 0,2,5-7")
    p.add_argument("--mavlink", required=True, action="append", metavar="URL",
                   help="pymavlink connection string: udpout:127.0.0.1:14540 (SITL), udpin:0.0.0.0:14540, /dev/ttyACM0, "
                        "...; with --ids once per id, in order")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                   help="zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", metavar="FILE", help="zenoh json5 config (TLS, auth, ACL)")
    p.add_argument("--zenoh-id", metavar="HEX", help="this process's zenoh id (a router's per-peer QoS rules name it)")
    p.add_argument("--run-id", default="default", help="bus key prefix sb/<run-id>/")
    p.add_argument("--mode", choices=("rigid-body", "multirotor"), default="rigid-body")
    keys = p.add_mutually_exclusive_group()
    keys.add_argument("--signing-key-file", metavar="F",
                      help="MAVLink 2 signing: the fleet secret (32 raw bytes or 64 hex chars); the link signs with "
                           "the key derived for system id + 1 (docs/security.md)")
    keys.add_argument("--vehicle-key-file", metavar="F",
                      help="MAVLink 2 signing with this vehicle's own key (as `swarm-bridge signing` prints it), so "
                           "the companion computer never holds the fleet secret")
    p.add_argument("--arm", action="store_true", help="arm after the mode switch")
    p.add_argument("--law", choices=AGENT_LAWS, help="override the scenario's control.law")
    p.add_argument("--heartbeat-timeout", type=positive(3600.0), default=4.0, metavar="S",
                   help="vehicle HEARTBEAT silence (wall s) that stops the agent with exit 3 (default 4)")
    p.add_argument("--no-reengage", action="store_true",
                   help="never re-request OFFBOARD/GUIDED after a failsafe caused by a pause of our own setpoints")
    p.add_argument("--connect-timeout", type=positive(3600.0), default=30.0, metavar="S",
                   help="how long to wait for the vehicle and the first measurements (default 30)")
    p.add_argument("--flight", action="store_true", default=None,
                   help="fly the whole mission (preflight, arm, takeoff, wait for the swarm, formation, land on "
                        "SIGINT) even if the scenario's [mission] takeoff is false")
    p.add_argument("--origin", metavar="LAT,LON,ALT", default=None,
                   help="shared NED origin of a flight (degrees, metres AMSL): positions on the bus are about it "
                        "(default: this vehicle's home)")
    p.add_argument("--rt-priority", type=integer(*PRIORITY_RANGE), default=None, metavar="N",
                   help="run SCHED_FIFO at priority N (1..99) so the camera -> setpoint path never waits behind "
                        "normal processes for a core; needs root or ulimit -r >= N (docs/rehearsal.md)")
    p.add_argument("--px4-velocity-only", action="store_true",
                   help="PX4 flights: velocity-only setpoints (type_mask 1479) instead of the integrated position "
                        "with velocity feed-forward (1472); for comparison")
    return p


def id_list(text: str) -> list[int]:
    """'0-3,7' -> [0, 1, 2, 3, 7] (agent ids 0..253, each once, in the order given)."""
    out: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: ids and ranges such as 0-9 or 0,2,5-7") from None
        if not (0 <= a <= b <= 253):
            raise argparse.ArgumentTypeError(f"{part!r}: ids from 0 to 253, ranges low-high")
        out.extend(range(a, b + 1))
    if len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"{text!r}: an id appears twice")
    return out


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    sc = load_scenario(args.scenario)
    from ..agent import Agent, AgentOptions
    from ..agent.host import AgentHost, host_exit_code
    from ..mavlink_signing import read_key_file

    check_run_id(args.run_id)
    key = read_key_file(args.signing_key_file) if args.signing_key_file else None
    link_key = read_key_file(args.vehicle_key_file, "--vehicle-key-file") if args.vehicle_key_file else None
    ids = args.ids if args.ids is not None else [args.agent_id]
    if len(args.mavlink) != len(ids):
        raise UserError(f"--mavlink: given {len(args.mavlink)} times for {len(ids)} agent(s); once per id")
    if args.ids is not None and link_key is not None and len(ids) > 1:
        raise UserError("--vehicle-key-file: one vehicle's key; with --ids give the fleet secret (--signing-key-file)")
    origin = parse_origin(args.origin)
    realtime(args.rt_priority, "swarm-bridge agent")  # before the sessions open: zenoh's threads inherit it
    opts = [AgentOptions(scenario=sc, agent_id=i, mavlink_url=url,
                         zenoh_connect=args.zenoh_connect, zenoh_config=args.zenoh_config, zenoh_id=args.zenoh_id,
                         run_id=args.run_id,
                         mode=args.mode, law=args.law, arm=args.arm, signing_key=key, link_signing_key=link_key,
                         heartbeat_timeout_s=args.heartbeat_timeout, reengage=not args.no_reengage,
                         connect_timeout_s=args.connect_timeout, flight=args.flight, origin=origin,
                         px4_position_setpoints=not args.px4_velocity_only) for i, url in zip(ids, args.mavlink)]
    if args.ids is None:
        runner = Agent(opts[0])
    else:
        for o in opts:
            if not 0 <= o.agent_id < sc.n:
                raise UserError(f"--ids {o.agent_id}: scenario {sc.name} has agents 0..{sc.n - 1}")
        runner = AgentHost(opts, zenoh_connect=args.zenoh_connect, zenoh_config=args.zenoh_config,
                           zenoh_id=args.zenoh_id)
    with stop_on_signals(runner.request_stop), runner:
        if args.ids is None:
            return runner.run()
        return host_exit_code(runner.run())
