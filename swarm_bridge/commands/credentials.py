"""`swarm-bridge credentials DIR`: bus credentials and zenoh configs for a deployment across
machines (swarm_bridge.bus.security.write_fleet; docs/security.md).

    swarm-bridge credentials DIR --run-id ID --agents N --host ADDR [--host ...]
        [--port 7447] [--auth mtls|usrpwd] [--install-dir PATH] [--valid-days 30]
"""

from __future__ import annotations

import argparse
import math

from swarm_bridge.errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UserError(message)


def main(argv: list[str]) -> int:
    ap = _Parser(prog="swarm-bridge credentials",
                 description="Make a CA, one certificate (or password) per process and every process's zenoh "
                             "config (router.json5, agent-<i>.json5, sensors.json5, recorder.json5, monitor.json5).")
    ap.add_argument("directory", help="output directory (created 0700)")
    ap.add_argument("--run-id", required=True, help="the bus run id the access rules name (sb/<run-id>/**)")
    ap.add_argument("--agents", type=int, required=True, help="number of vehicles")
    ap.add_argument("--host", action="append", required=True,
                    help="router address or DNS name the clients connect to (repeat; the first is used in the configs)")
    ap.add_argument("--port", type=int, default=7447)
    ap.add_argument("--auth", choices=("mtls", "usrpwd"), default="mtls")
    ap.add_argument("--install-dir", default=None, help="where the files will live on the target machines")
    ap.add_argument("--valid-days", type=float, default=30.0)
    a = ap.parse_args(argv)
    if not 1 <= a.agents <= 254:
        raise UserError(f"--agents {a.agents}: 1 to 254")
    if not 1 <= a.port <= 65535:
        raise UserError(f"--port {a.port}: 1 to 65535")
    if not (a.valid_days > 0 and math.isfinite(a.valid_days)):
        raise UserError(f"--valid-days {a.valid_days!r}: a positive number")
    from swarm_bridge.bus import security

    try:
        out = security.write_fleet(a.directory, a.run_id, a.agents, a.host, port=a.port, auth=a.auth,
                                   install_dir=a.install_dir, valid_days=a.valid_days)
    except (security.SecurityError, ValueError) as e:
        raise UserError(str(e)) from None
    for role, path in out.items():
        print(f"{role:10s} {path}")
    return 0
