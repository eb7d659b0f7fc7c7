"""`swarm-bridge` command line: a thin dispatcher.

Each subcommand lives in `swarm_bridge.commands.<name>` and exposes `main(argv) -> int`; it is
imported only when used, so `swarm-bridge simulate` does not pay for zenoh or rerun imports.
User errors (ScenarioError, UserError) become one line on stderr and exit code 2.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, str] = {
    "simulate": "batch-simulate a scenario (vectorized, many runs at once)",
    "rigidity": "rank test of a scenario's graph; flexible motions; minimal rigid edge set",
    "bench": "benchmarks printed side by side",
    "rehearse": "rehearse a scenario: SITL world + sensors + one agent process per vehicle + recorder",
    "agent": "the per-vehicle controller process (companion computer)",
    "sensors": "ground-station cameras and ranges from every vehicle's MAVLink telemetry (real autopilots)",
    "fly": "the whole flight (takeoff, formation, landing) of vehicles already running",
    "router": "a router-mode Zenoh session for multi-machine setups",
    "monitor": "the formation monitor as a bus node (ground station): metrics, summary, lost agents",
    "record": "subscribe on the bus and record to rerun (.rrd, viewer, gRPC)",
    "review": "read an .rrd back: convergence, errors, failsafes, latency; plots",
    "credentials": "bus certificates and zenoh configs for a deployment across machines",
    "signing": "the per-vehicle MAVLink 2 signing keys of a fleet secret (what SETUP_SIGNING sets)",
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: swarm-bridge COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name.ljust(width)}  {text}" for name, text in COMMANDS.items()]
    lines += ["", "swarm-bridge COMMAND --help shows a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"swarm-bridge: error: unknown command {name!r} (one of: {', '.join(COMMANDS)}; "
              f"swarm-bridge --help)", file=sys.stderr)
        return 2
    from controllers.scenario import ScenarioError
    from swarm_bridge.errors import UserError

    try:
        module = importlib.import_module(f"swarm_bridge.commands.{name}")
        return int(module.main(rest) or 0)
    except (ScenarioError, UserError) as e:
        print(f"swarm-bridge {name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
