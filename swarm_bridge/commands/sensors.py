"""`swarm-bridge sensors`: Camera and Range on the bus from the vehicles' own telemetry (ground station).

    swarm-bridge sensors SCENARIO --vehicle I=URL [--vehicle ...] [--origin LAT,LON,ALT | --origin home:I]
        [--zenoh-connect EP ...] [--zenoh-config F] [--run-id ID] [--seed N] [--speedup S]
        [--clock-hz HZ | --no-clock] [--telemetry-hz HZ] [--hold-s S] [--max-extrapolation-s S]
        [--stale-after-s S] [--pose-hz HZ] [--duration S] [--rt-priority N] [--json]

Every vehicle's pose comes over a MAVLink link of its own (URL: stub `udpout:127.0.0.1:BASE+I`,
ArduCopter SITL `tcp:127.0.0.1:5762+10I`; PX4 SITL's shared GCS port is not supported yet); docs/bus.md
("Ground-station sensors") has the frames, the time base and the counters. Prints
`swarm-bridge sensors: ready n=<n>` once its bus session is open. SIGINT/SIGTERM: clean stop,
exit 0; `--json`: the counters as one JSON line on stdout at exit. Bad input: one line, exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys

from controllers.geodesy import Geodetic
from controllers.scenario import load_scenario

from ..cli_args import Parser, check_run_id, integer, non_negative, parse_origin, parse_vehicle_urls, positive
from ..errors import UserError
from ..procs import stop_on_signals
from ..realtime import PRIORITY_RANGE, realtime


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="swarm-bridge sensors", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", help="built-in scenario name or TOML path (the same as the agents')")
    p.add_argument("--vehicle", action="append", default=[], metavar="I=URL", required=True,
                   help="agent I is the vehicle at pymavlink URL (one per agent)")
    p.add_argument("--origin", default="home:0", metavar="LAT,LON,ALT|home:I",
                   help="the shared NED origin: a geodetic point, or vehicle I's HOME_POSITION (default home:0); "
                        "a negative latitude needs --origin=-35.36,...")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="EP")
    p.add_argument("--zenoh-config", metavar="FILE")
    p.add_argument("--run-id", default="default")
    p.add_argument("--seed", type=integer(0, 2**63 - 1), default=0, help="seed of the sensor noise")
    p.add_argument("--speedup", type=positive(1000.0), default=1.0,
                   help="bus seconds per wall second (only for a stub running faster than real time)")
    p.add_argument("--clock-hz", type=positive(10000.0), default=50.0, help="bus Clock messages per second (default 50)")
    p.add_argument("--no-clock", action="store_true", help="publish no Clock (someone else owns it)")
    p.add_argument("--telemetry-hz", type=positive(10000.0), default=50.0,
                   help="GLOBAL_POSITION_INT and ATTITUDE_QUATERNION rate asked of each vehicle (default 50)")
    p.add_argument("--hold-s", type=non_negative(10.0), default=0.03,
                   help="measure an exposure this long after it, so the telemetry around it has arrived (default 0.03)")
    p.add_argument("--max-extrapolation-s", type=non_negative(10.0), default=0.05,
                   help="extrapolate a pose past its newest sample by at most this (default 0.05)")
    p.add_argument("--stale-after-s", type=positive(3600.0), default=0.5,
                   help="a vehicle without telemetry for this long is stale: not measured, measures nothing (default 0.5)")
    p.add_argument("--pose-hz", type=positive(10000.0), default=10.0, help="Pose messages per second per vehicle (default 10)")
    p.add_argument("--duration", type=positive(), help="stop after this many bus seconds")
    p.add_argument("--rt-priority", type=integer(*PRIORITY_RANGE), default=None, metavar="N",
                   help="run SCHED_FIFO at priority N (1..99): the cameras' exposures never wait behind normal "
                        "processes for a core; needs root or ulimit -r >= N (docs/performance.md)")
    p.add_argument("--json", action="store_true", help="print the counters as one JSON line at exit")
    return p


def _origin(text: str) -> tuple[Geodetic | None, int]:
    if text.startswith("home:"):
        k = text[5:]
        if not k.isdigit():
            raise UserError(f"--origin: expected home:I or LAT,LON,ALT, got {text!r}")
        return None, int(k)
    return parse_origin(text), 0


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    sc = load_scenario(args.scenario)
    from ..sensors import GroundSensors, SensorsOptions

    check_run_id(args.run_id)
    origin, home_k = _origin(args.origin)
    opts = SensorsOptions(
        scenario=sc, vehicles=parse_vehicle_urls(args.vehicle, "--vehicle"), origin=origin, origin_home=home_k,
        zenoh_connect=args.zenoh_connect, zenoh_config=args.zenoh_config, run_id=args.run_id, seed=args.seed,
        speedup=args.speedup, clock_hz=None if args.no_clock else args.clock_hz, telemetry_hz=args.telemetry_hz,
        hold_s=args.hold_s, max_extrapolation_s=args.max_extrapolation_s, stale_after_s=args.stale_after_s,
        pose_hz=args.pose_hz, duration_s=args.duration)
    if args.duration is not None and not args.duration > 0:
        raise UserError(f"--duration: must be > 0, got {args.duration:g}")
    realtime(args.rt_priority, "swarm-bridge sensors")  # before the session opens: zenoh's threads inherit it
    gs = GroundSensors(opts)
    with stop_on_signals(gs.request_stop), gs:
        print(f"swarm-bridge sensors: ready n={sc.n}", flush=True)
        code = gs.run()
    if args.json:
        print(json.dumps(gs.stats()), flush=True)
    else:
        print(f"swarm-bridge sensors: {json.dumps(gs.stats())}", file=sys.stderr, flush=True)
    return code
