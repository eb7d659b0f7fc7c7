"""`swarm-sitl`: one process hosting every vehicle of a scenario as a MAVLink 2 endpoint.

    swarm-sitl SCENARIO [--base-port 14540] [--autopilot px4|ardupilot]
               [--airframe rigid-body|multirotor] [--speedup X] [--signing-key-file F] [--seed N]
               [--zenoh-connect EP ...] [--zenoh-config F] [--run-id ID] [--physics-hz 200]
               [--push HOST:PORT] [--max-speed M/S] [--max-rate RAD/S] [--response-time S]
               [--duration S] [--stats] [--origin LAT,LON,ALT] [--home I=LAT,LON[,ALT] ...]
               [--on-ground] [--local-frame shared|home] [--no-sensors] [--no-clock]
               [--refuse-arm I ...]

Vehicle i listens on UDP 127.0.0.1:(base + i) as system i + 1, component 1. `--push H:P` also
sends vehicle i's traffic to H:(P + i). Prints `swarm-sitl: ready n=<n> ports=<a>..<b>` once
bound. User errors (missing scenario, port in use, bad key file, bad flag): one line on stderr,
exit 2. SIGINT/SIGTERM: clean stop, exit 0. `--stats`: a JSON line of loop statistics on stderr
at exit. Signing key file: 32 raw bytes or 64 hex characters.

Geodesy: the world frame is the local NED tangent frame at `--origin` (exact WGS-84,
controllers/geodesy.py); GLOBAL_POSITION_INT reports each vehicle's true geodetic position,
attitude and velocities are reported in the vehicle's own local NED (as a real autopilot does),
and each vehicle's home (HOME_POSITION, PX4 takeoff altitude reference) is the ground below its
start. `--on-ground` starts every vehicle landed and disarmed (the whole flight: arm, take off,
fly, land, auto-disarm); `--no-sensors --no-clock` leave the bus's measurements and Clock to the
ground-station `swarm-bridge sensors`.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

from controllers.scenario import LIMITS, POSITION_LIMIT_M
from swarm_bridge.cli_args import Parser, integer, non_negative, number, parse_origin, positive
from swarm_bridge.errors import UserError
from swarm_bridge.procs import stop_on_signals
from swarm_bridge.realtime import PRIORITY_RANGE, realtime
from swarm_bridge import autopilot_profiles

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="swarm-sitl", description="Multi-vehicle kinematic SITL speaking MAVLink 2 (PX4 / ArduCopter flavour).")
    p.add_argument("scenario", help="built-in scenario name or TOML path")
    p.add_argument("--base-port", type=int, default=14540, help="vehicle i listens on base+i (default 14540)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--autopilot", choices=autopilot_profiles.NAMES, default="px4")
    p.add_argument("--airframe", choices=("rigid-body", "multirotor"), default="rigid-body")
    p.add_argument("--speedup", type=positive(1000.0), default=1.0, help="sim seconds per wall second (default 1.0)")
    p.add_argument("--physics-hz", type=number(1.0, False, 10000.0), default=200.0)
    p.add_argument("--signing-key-file", help="MAVLink 2 signing key: 32 raw bytes or 64 hex chars; signing then required")
    p.add_argument("--seed", type=int, default=0, help="seed for the sensor publisher's noise")
    p.add_argument("--push", metavar="HOST:PORT", help="also send vehicle i's traffic to HOST:(PORT+i)")
    p.add_argument("--max-speed", type=number(*LIMITS["max_speed"]), help="vehicle speed limit m/s (default: scenario control.max_speed)")
    p.add_argument("--max-rate", type=number(*LIMITS["max_rate"]), help="vehicle rate limit rad/s (default: scenario control.max_rate)")
    p.add_argument("--response-time", type=non_negative(10.0), help="first-order lag s (default 0 rigid-body, 0.3 multirotor)")
    p.add_argument("--duration", type=positive(), help="stop after this many sim seconds")
    p.add_argument("--stats", action="store_true", help="print loop statistics as JSON on stderr at exit")
    p.add_argument("--max-catchup", type=positive(), metavar="S",
                   help="when more than S sim seconds behind, slip the clock instead of catching up (default: catch up)")
    p.add_argument("--clock-hz", type=positive(10000.0), default=100.0, metavar="HZ",
                   help="sim Clock messages per sim second on the bus (default 100)")
    p.add_argument("--camera-group", type=integer(1, 254), default=1, metavar="K",
                   help="cameras of each K consecutive vehicles share one shutter phase (the agents one process "
                        "hosts: it then wakes once per exposure for all of them); default 1: every camera its own")
    p.add_argument("--rt-priority", type=integer(*PRIORITY_RANGE), default=None, metavar="N",
                   help="run SCHED_FIFO at priority N (1..99): the physics and the sensors' puts never wait behind "
                        "normal processes for a core; needs root or ulimit -r >= N")
    p.add_argument("--zenoh-connect", nargs="+", action="extend", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-config", metavar="FILE")
    p.add_argument("--run-id", default="run")
    p.add_argument("--origin", metavar="LAT,LON,ALT",
                   help="geodetic origin of the world frame (NED 0, 0, 0; the ground is its tangent plane z = 0); "
                        "default 47.397742,8.545594,488 (PX4 SITL's home)")
    p.add_argument("--home", action="append", default=[], metavar="I=LAT,LON[,ALT]",
                   help="vehicle I starts above (or, with --on-ground, at) this geodetic point instead of its scenario "
                        "position; repeatable. Its home is the ground below its start (the ground is z = 0: ALT, if "
                        "given, is checked to be within 1 m of it)")
    p.add_argument("--on-ground", action="store_true",
                   help="vehicles start landed and disarmed at z = 0 below their start (multirotor only): take off with "
                        "MAV_CMD_NAV_TAKEOFF (ArduPilot GUIDED, PX4 AUTO.TAKEOFF) or an OFFBOARD climb")
    p.add_argument("--local-frame", choices=("shared", "home"), default="shared",
                   help="LOCAL_POSITION_NED in the world frame (shared, default) or, as real autopilots, relative to "
                        "each vehicle's own home (home)")
    p.add_argument("--no-sensors", action="store_true",
                   help="publish no simulated Camera/Range (the ground-station `swarm-bridge sensors` measures from "
                        "the vehicles' telemetry instead)")
    p.add_argument("--no-clock", action="store_true",
                   help="publish no sim Clock on the bus (whoever publishes the measurements owns the Clock)")
    p.add_argument("--refuse-arm", type=int, action="append", default=[], metavar="I",
                   help="fault injection: vehicle I refuses to arm (PX4 DENIED, ArduPilot FAILED, with a PreArm "
                        "STATUSTEXT); repeatable")
    p.add_argument("--no-sensor-batching", action="store_true",
                   help="publish every camera/range message express (default: each burst of n messages "
                        "batched, flushed by its last one)")
    return p


def _parse_push(text: str | None) -> tuple[str, int] | None:
    if text is None:
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"--push must be HOST:PORT, got {text!r}")
    return host, int(port)


def _start_state(scenario, args):
    """-> (p0_ned (n, 3), R0 (n, 3, 3), origin, homes_ned (n, 3)): the scenario's start, moved to
    the --home points and onto the ground (--on-ground); each home is the ground below the start."""
    import numpy as np

    from controllers import geodesy

    from .autopilot import GeoOrigin

    p0, R0 = scenario.initial_state(0)
    p0 = np.array(p0, dtype=float)
    g = parse_origin(args.origin) if args.origin else GeoOrigin()
    origin = GeoOrigin(g.lat_deg, g.lon_deg, g.alt_m)
    for text in args.home:
        idx, sep, rest = text.partition("=")
        if not sep or not idx.strip().isdigit() or not 0 <= int(idx) < scenario.n:
            raise UserError(f"--home must be I=LAT,LON[,ALT] with 0 <= I < {scenario.n}, got {text!r}")
        parts = rest.split(",")
        try:
            g = geodesy.Geodetic.parse(rest if len(parts) > 2 else rest + f",{origin.alt_m}")
        except ValueError as e:
            raise UserError(f"--home {idx}: {e}") from None
        ned = geodesy.geodetic_to_ned(g.lat_deg, g.lon_deg, g.alt_m, origin)
        if not np.abs(ned[:2]).max() <= POSITION_LIMIT_M:
            raise UserError(f"--home {idx}: {np.hypot(*ned[:2]):.4g} m from --origin, more than the "
                            f"{POSITION_LIMIT_M:g} m a local NED frame covers here")
        if len(parts) > 2 and abs(ned[2]) > 1.0:
            raise UserError(f"--home {idx}: altitude {g.alt_m:g} m is {ned[2]:+.1f} m off the ground (the stub's ground "
                            f"is the tangent plane at --origin, altitude {origin.alt_m:g} m)")
        p0[int(idx), :2] = ned[:2]
    if args.on_ground:
        if args.airframe != "multirotor":
            raise UserError("--on-ground needs --airframe multirotor (a rigid body has no ground)")
        p0[:, 2] = 0.0
    homes = p0.copy()
    homes[:, 2] = 0.0
    return p0, R0, origin, homes


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _main(argv)
    except UserError as e:
        print(f"swarm-sitl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


def _main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if not 0 < args.base_port < 65536:
        raise UserError(f"--base-port must be in 1..65535, got {args.base_port}")
    push = _parse_push(args.push)
    realtime(args.rt_priority, "swarm-sitl")  # before the bus session opens: zenoh's threads inherit it

    from controllers.scenario import ScenarioError, load_scenario

    from swarm_bridge.mavlink_signing import SigningKeyError, read_key_file

    from .server import PortInUse, Sitl

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as e:
        raise UserError(str(e)) from None
    if args.base_port + scenario.n - 1 > 65535:
        raise UserError(f"--base-port {args.base_port} + {scenario.n} vehicles exceeds port 65535")
    key = None
    if args.signing_key_file:
        try:
            key = read_key_file(args.signing_key_file)
        except SigningKeyError as e:
            raise UserError(str(e)) from None
    p0, R0, origin, homes_ned = _start_state(scenario, args)
    sitl = Sitl.create(
        p0, R0, autopilot=args.autopilot, airframe=args.airframe, physics_hz=args.physics_hz,
        max_speed=args.max_speed if args.max_speed is not None else scenario.control.max_speed,
        max_rate=args.max_rate if args.max_rate is not None else scenario.control.max_rate,
        response_time=args.response_time, secret_key=key,
        host=args.host, base_port=args.base_port, push=push, speedup=args.speedup,
        origin=origin, homes_ned=homes_ned, local_frame=args.local_frame,
    )
    if args.max_catchup is not None:
        sitl.max_catchup_s = args.max_catchup
    for i in args.refuse_arm:
        if not 0 <= i < scenario.n:
            raise UserError(f"--refuse-arm {i}: no such vehicle (0..{scenario.n - 1})")
        sitl.fleet.refuse_arm[i] = True
    try:
        sitl.bind()
    except PortInUse as e:
        raise UserError(str(e)) from None

    pub = None
    with stop_on_signals(sitl.stop):
        try:
            if args.zenoh_connect or args.zenoh_config:
                from .sensors import SensorPublisher  # lazily: zenoh only when asked for

                try:
                    pub = SensorPublisher.open(scenario, connect=list(args.zenoh_connect), config_file=args.zenoh_config,
                                               run_id=args.run_id, seed=args.seed, speedup=args.speedup,
                                               clock_hz=args.clock_hz, batch_bursts=not args.no_sensor_batching,
                                               cameras=not args.no_sensors, clock=not args.no_clock,
                                               camera_group=args.camera_group)
                except (UserError, ValueError) as e:  # BusError is a UserError
                    raise UserError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
                sitl.world.tick_hooks.append(pub.on_tick)
            a, b = sitl.ports
            print(f"swarm-sitl: ready n={scenario.n} ports={a}..{b}", flush=True)
            stats = sitl.run(duration=args.duration)
            if args.stats:
                print(json.dumps(asdict(stats)), file=sys.stderr, flush=True)
        finally:
            try:
                if pub is not None:
                    pub.close()
            finally:
                sitl.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
