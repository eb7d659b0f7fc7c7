"""`swarm-bridge rehearse [SCENARIO]`: rehearse a formation with the SITL, one agent process per
vehicle, the bus and the recorder; live table; summary; exit 0 only if the formation converged.

Exit codes: 0 converged, 1 not converged, an agent process died (unless the scenario sets
[sim] allow_agent_loss) or the rehearsal failed (a child died, ...), 2 user error,
130 interrupted before any metrics. A whole flight (--sitl-binary, fly): 0 converged, landed,
no failsafe, no vehicle failed; 3 completed with faults (the vehicles that flew converged and all
are on the ground, but a vehicle failed or was lost, or a failsafe fired); 1 the flight failed. SIGINT and SIGTERM share one stop path (agents hold first).
"""

from __future__ import annotations

import argparse
import json
import sys

from controllers import law_registry
from controllers.scenario import LIMITS
from swarm_bridge import autopilot_profiles
from swarm_bridge.cli_args import Parser, integer, number, port, positive
from swarm_bridge.errors import UserError
from swarm_bridge.procs import stop_on_signals
from swarm_bridge.realtime import BASE_RANGE


UNTIL_CONVERGED_HOLD_S = 3.0


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(
        prog="swarm-bridge rehearse",
        description="Rehearse a scenario: SITL world with its sensors, one `swarm-bridge agent` per vehicle "
                    "(one process each up to 16 vehicles, above that several per process) over zenoh + MAVLink, "
                    "the recorder, a live table and a summary. "
                    "Exit 0 only if the formation converged.")
    ap.add_argument("scenario", nargs="?", default="cube8", help="built-in name or TOML path (default cube8)")
    ap.add_argument("--duration", type=number(*LIMITS["duration"]), default=None,
                    help="sim seconds to fly once every agent reports (default: the scenario's [sim] duration)")
    ap.add_argument("--until-converged", dest="until_converged", type=positive(LIMITS["duration"][2]), nargs="?", const=UNTIL_CONVERGED_HOLD_S,
                    default=None, metavar="HOLD_S",
                    help="end the run once the formation has stayed converged (every agent reporting) for HOLD_S "
                         f"sim seconds (default {UNTIL_CONVERGED_HOLD_S:g}); --duration stays the cap")
    ap.add_argument("--speedup", type=positive(1000.0), default=1.0, help="sim seconds per wall second (default 1)")
    ap.add_argument("--rrd", default=None, help="write the recording to this .rrd file (default: in the run dir)")
    ap.add_argument("--no-record", action="store_true", help="do not start the recorder")
    ap.add_argument("--viewer", action="store_true", help="the recorder also spawns a rerun viewer (needs a display)")
    ap.add_argument("--serve", type=port, metavar="PORT", default=None,
                    help="the recorder also serves gRPC on 127.0.0.1:PORT (rerun rerun+http://127.0.0.1:PORT/proxy)")
    ap.add_argument("--json", action="store_true",
                    help="print one JSON summary as the last line of stdout (the live table goes to stderr)")
    ap.add_argument("--autopilot", default="px4", metavar="px4|ardupilot|LIST",
                    help="the autopilot the stub plays (default px4); with --sitl-binary the real one, or a per-vehicle "
                         "list px4,ardupilot,... (a mixed fleet)")
    ap.add_argument("--sitl-binary", action="append", default=[], metavar="[KIND=]PATH",
                    help="fly real autopilot SITL processes instead of the stub (ArduCopter `arducopter`, PX4 `bin/px4`; "
                         "repeat as ardupilot=PATH px4=PATH for a mixed fleet): the whole flight, with the ground-station "
                         "sensors (swarm_bridge.flight_rehearsal)")
    ap.add_argument("--px4-gnss", default="sih", choices=("sih", "rtk"),
                    help="PX4 SIH's GNSS with --sitl-binary: sih = its own GPS model (default); rtk = an RTK-grade fix "
                         "of SIH's ground truth (sitl/px4_gnss.py; docs/flying.md, PX4 SIH)")
    ap.add_argument("--airframe", default="rigid-body", choices=("rigid-body", "multirotor"),
                    help="SITL airframe; the agents use the matching --mode")
    ap.add_argument("--law", "--agents-law", dest="law", default=None,
                    choices=law_registry.names(),
                    help="override the scenario's control law")
    ap.add_argument("--control-hz", type=float, default=None, metavar="HZ",
                    help="override the scenario's [control] rate_hz (every agent's setpoint rate)")
    ap.add_argument("--camera-hz", type=float, default=None, metavar="HZ",
                    help="override the scenario's [sensors] rate_hz (every camera and range)")
    ap.add_argument("--run-dir", default=None, help="directory for per-process logs (default: a new temp dir)")
    ap.add_argument("--run-id", default=None, help="bus run id, key prefix sb/<run-id>/ (default: a fresh one)")
    ap.add_argument("--seed", type=integer(0, 2**63 - 1), default=0, help="sensor noise seed passed to the SITL")
    ap.add_argument("--agents-per-process", type=_agents_per_process, default="auto", metavar="K|auto",
                    help="host K agents in each agent process (each still its own agent: own link, measurements, "
                         "Share, State); auto (the default): one per process up to 16 vehicles, else two processes "
                         "per core; one per process with --hosts, --sitl-binary or a [mission] (docs/rehearsal.md)")
    ap.add_argument("--quiet", action="store_true", help="no live table")
    ap.add_argument("--hosts", type=int, metavar="K", default=None,
                    help="spread the run over a ground station and K agent hosts, built as network "
                         "namespaces (root); see docs/deployment.md")
    ap.add_argument("--bus-auth", default="mtls", choices=("mtls", "usrpwd", "none"),
                    help="bus security: mtls (default: per-run CA and certificates, access control per "
                         "process), usrpwd (per-process passwords, same access control), none (open bus, "
                         "or --zenoh-config's own settings); see docs/security.md")
    ap.add_argument("--rt-priority", type=integer(*BASE_RANGE), default=None, metavar="N",
                    help="run the camera -> setpoint path SCHED_FIFO: the SITL at priority N (1..97), the hub's "
                         "router threads at N + 1, the agents at N + 2; needs root or ulimit -r >= N + 2 "
                         "(docs/performance.md)")
    ap.add_argument("--zenoh-config", metavar="FILE", default=None,
                    help="zenoh json5 config every bus session starts from (the hub runs it as a router, "
                         "the children as clients); --bus-auth mtls/usrpwd replace its TLS, auth and ACL")
    return ap


def _agents_per_process(text: str):
    if text == "auto":
        return "auto"
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1 or auto, got {text!r}") from None
    if not 1 <= k <= 254:
        raise argparse.ArgumentTypeError(f"must be 1..254 or auto, got {k}")
    return k


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def print_summary(summary: dict, stream, title: str = "rehearsal") -> None:
    keys = ("converged", "time_to_converge", "bearing_error", "distance_error", "shape_error", "cost",
            "scale_initial", "scale_final", "centroid_drift", "steps", "wall_time_s", "setpoints_sent",
            "measurements_dropped", "payloads_rejected", "failsafe_events", "offboard_exits", "latency_steady_p50_ms",
            "latency_steady_p99_ms", "latency_startup_p99_ms", "ended_converged", "landed", "phase_times_s",
            "cpu_per_vehicle", "sensors", "origin")
    print(f"{title} {summary.get('scenario')} (n={summary.get('n')}, law {summary.get('law')}, "
          f"{summary.get('autopilot')}, {summary.get('airframe')}, speedup {summary.get('speedup')}):", file=stream)
    for k in keys:
        if k in summary or k in keys[:20]:
            print(f"  {k:22s} {_fmt(summary.get(k))}", file=stream)
    for k, v in summary.items():
        if k.startswith("recorder_"):
            print(f"  {k:22s} {_fmt(v)}", file=stream)
    eff = summary.get("sitl_effective_speedup")
    if eff is not None:
        warn = "  (the machine did not keep up)" if eff < 0.95 * float(summary.get("speedup") or 1) else ""
        print(f"  {'sim/wall (SITL)':22s} {eff:.3g}{warn}", file=stream)
    if summary.get("rrd"):
        print(f"  {'rrd':22s} {summary['rrd']}", file=stream)
    print(f"  {'logs':22s} {summary.get('run_dir')}", file=stream)
    dead = summary.get("dead_agents") or {}
    if dead:
        allowed = " (allowed by the scenario)" if summary.get("agent_loss_allowed") else ""
        print(f"  {'dead_agents':22s} " + ", ".join(f"{k} (exit {v})" for k, v in dead.items()) + allowed, file=stream)
    if summary.get("error"):
        print(f"  {'error':22s} {summary['error']}", file=stream)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.agents_per_process not in (1, "auto") and (args.hosts is not None or args.sitl_binary):
        raise UserError("--agents-per-process: one agent per process with --hosts and --sitl-binary")
    if args.hosts is not None:
        from swarm_bridge.commands.rehearse_hosts import main_hosts

        return main_hosts(args)
    from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig, RehearsalError

    if args.no_record and (args.viewer or args.serve is not None):
        raise UserError("--viewer/--serve need the recorder: drop --no-record")
    table_stream = None if args.quiet else (sys.stderr if args.json else sys.stdout)
    cfg = RehearsalConfig(
        scenario=args.scenario, duration=args.duration, until_converged_s=args.until_converged, speedup=args.speedup, rrd=args.rrd,
        record=not args.no_record, viewer=args.viewer, serve_port=args.serve, autopilot=args.autopilot, airframe=args.airframe, law=args.law,
        control_hz=args.control_hz, camera_hz=args.camera_hz,
        run_dir=args.run_dir, run_id=args.run_id, seed=args.seed, table_stream=table_stream,
        bus_auth=args.bus_auth, zenoh_config=args.zenoh_config, agents_per_process=_resolve_k(args),
        rt_priority=args.rt_priority)
    with stop_on_signals() as stop:
        if args.sitl_binary:  # real autopilots: the whole flight
            from swarm_bridge.flight_rehearsal import flight_rehearsal_from_args

            rh = flight_rehearsal_from_args(cfg, args.autopilot, args.sitl_binary, stop, px4_gnss=args.px4_gnss)
        else:
            if args.autopilot not in autopilot_profiles.NAMES:
                raise UserError(f"--autopilot {args.autopilot!r}: the stub plays {' or '.join(autopilot_profiles.NAMES)} "
                                "(a per-vehicle list "
                                "needs --sitl-binary)")
            from swarm_bridge.flight_rehearsal import stub_flight_from_args

            # [mission] takeoff: the whole flight, the stub on the ground, measured from its telemetry
            rh = stub_flight_from_args(cfg, stop) or Rehearsal(cfg, stop_event=stop)  # UserError -> exit 2
        failure = run_through(rh, (RehearsalError,))
    return report(args, rh.summary(), failure or rh.error, rh.interrupted and not rh.core.rows)


def _resolve_k(args) -> int:
    """--agents-per-process: auto from the swarm size and this machine's cores (one per process
    for a whole flight: real autopilots, or a scenario with a [mission])."""
    if args.agents_per_process != "auto":
        return args.agents_per_process
    if args.hosts is not None or args.sitl_binary:
        return 1
    import os

    from controllers.scenario import load_scenario
    from swarm_bridge.agent_hosts import auto_k

    sc = load_scenario(args.scenario)
    if sc.mission.takeoff:
        return 1
    return auto_k(sc.n, len(os.sched_getaffinity(0)))


def run_through(rh, errors: tuple[type[BaseException], ...]) -> str | None:
    """start() and run() a rehearsal, stop() it always; -> the text of a failure in `errors`, else None."""
    try:
        rh.start()
        rh.run()
    except errors as e:
        return str(e)
    finally:
        rh.stop()
    return None


def report(args, summary: dict, failure: str | None, interrupted_early: bool, extra: tuple[str, ...] = (),
           prog: str = "swarm-bridge rehearse", title: str = "rehearsal") -> int:
    """Print the summary (table; --json: one JSON line last on stdout) -> the exit code."""
    if failure and "error" not in summary:
        summary["error"] = failure.splitlines()[0]
        summary["converged"] = False
    out = sys.stderr if args.json else sys.stdout
    if failure:
        print(f"{prog}: {failure}", file=sys.stderr)
    print_summary(summary, out, title)
    for k in extra:
        print(f"  {k:22s} {summary.get(k)}", file=out)
    if args.json:
        print(json.dumps(summary, allow_nan=False, default=_json_default), flush=True)
    return exit_code(summary, interrupted_early)


def exit_code(summary: dict, interrupted_early: bool = False) -> int:
    """130 interrupted before any metrics; 1 an agent died (unless the scenario allows it) or not
    converged; else 0."""
    if interrupted_early:
        return 130
    if "landed" in summary:  # a whole flight (rehearse --sitl-binary, fly): landed, no failsafe, no fault
        from swarm_bridge.flight_rehearsal import flight_exit_code

        return flight_exit_code(summary)
    if summary.get("dead_agents") and not summary.get("agent_loss_allowed"):
        return 1  # a vehicle's controller died: not a successful rehearsal, converged or not
    return 0 if summary.get("converged") else 1


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)
