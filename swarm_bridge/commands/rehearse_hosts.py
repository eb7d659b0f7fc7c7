"""`swarm-bridge rehearse --hosts K`: the rehearsal over a ground station and K agent hosts, each a
network namespace made for the run (swarm_bridge.netns, needs root) and removed after it; the
processes, routers and links of swarm_bridge.multihost. Same summary and exit codes as rehearse.
"""

from __future__ import annotations

from swarm_bridge.errors import UserError

UNSUPPORTED = ("law", "control_hz", "camera_hz", "viewer", "serve", "until_converged")


def main_hosts(args) -> int:
    from swarm_bridge.commands.rehearse import report, run_through
    from swarm_bridge.procs import stop_on_signals
    from swarm_bridge.multihost import HostsConfig, MultiHostRehearsal
    from swarm_bridge.netns import NetnsError, NetnsLab, netns_available
    from swarm_bridge.rehearsal import RehearsalError

    if args.hosts < 1:
        raise UserError(f"--hosts {args.hosts}: at least 1 agent host")
    for name in UNSUPPORTED:
        if getattr(args, name, None) not in (None, False):
            raise UserError(f"--{name.replace('_', '-')} is not supported with --hosts")
    reason = netns_available()
    if reason:
        raise UserError(f"--hosts needs network namespaces: {reason}")
    cfg = HostsConfig(scenario=args.scenario, agent_hosts=args.hosts, duration=args.duration, speedup=args.speedup,
                      autopilot=args.autopilot, airframe=args.airframe, seed=args.seed, run_dir=args.run_dir,
                      run_id=args.run_id, record=not args.no_record, rrd=args.rrd)
    with stop_on_signals() as stop, NetnsLab(k=args.hosts) as lab:
        mh = MultiHostRehearsal(cfg, lab, stop_event=stop)
        failure = run_through(mh, (RehearsalError, NetnsError))
    return report(args, mh.summary(), failure or mh.error, mh.interrupted and not mh.summary().get("steps"),
                  extra=("hosts", "router_cpu_frac", "reporting_gaps", "agents_lost"))
