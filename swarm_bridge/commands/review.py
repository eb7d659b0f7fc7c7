"""`swarm-bridge review FILE.rrd [--json] [--plot FILE.png] [--open]`: read a recording back.

Reports duration, agents, convergence time and final errors (controllers.metrics.summarize
over the logged metric series: the same keys and values as the rehearsal's or simulation's
own summary), failsafe events, dropped and rejected messages, latency percentiles. Works on a
file left by a killed recorder (no footer). `--plot` draws trajectories with the target and
the error norms over time; `--open` launches the rerun viewer on the file.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys

from swarm_bridge.cli_args import Parser
from swarm_bridge.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="swarm-bridge review", description="review an .rrd recording")
    ap.add_argument("file", metavar="FILE.rrd")
    ap.add_argument("--json", action="store_true", help="print the report as one JSON object")
    ap.add_argument("--plot", metavar="FILE.png", help="draw trajectories and error norms (matplotlib)")
    ap.add_argument("--open", action="store_true", help="open the file in the rerun viewer")
    ap.add_argument("--recording-id", metavar="ID", help="which recording of a merged file (default: the first)")
    return ap


def _fmt(x, unit: str = "", spec: str = ".4g") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:{spec}}{unit}"
    return f"{x}{unit}"


def text_report(report: dict) -> str:
    r = report
    lines = [
        f"{r['file']}: {r['source']} of {r['scenario'] or '?'}, {r['n_agents']} agents, "
        f"{_fmt(r['duration_s'], ' s', '.2f')} sim time{'' if r['complete'] else ' (no recorder summary: recorder was killed?)'}",
        f"  converged {_fmt(r['converged'])}, time to converge {_fmt(r['time_to_converge'], ' s')} "
        f"(tolerance {_fmt(r['tolerance'])}, {r['metrics_samples']} metric samples)",
        f"  final: bearing error {_fmt(r['bearing_error'])}, distance error {_fmt(r['distance_error'], ' m')}, "
        f"shape error {_fmt(r['shape_error'])}, cost {_fmt(r['cost'])}, scale {_fmt(r['scale_initial'], ' m')} -> "
        f"{_fmt(r['scale_final'], ' m')}",
        f"  states {r['states']} ({len(r['states_per_agent'])} agents), seq gaps {r['state_seq_gaps']}, "
        f"rejected payloads (agents) {r['payloads_rejected']}, recorder rejected {_fmt(r['rejected_messages'])}, "
        f"measurements dropped {r['measurements_dropped']}, stale {r['stale_count']}",
        f"  failsafe events {r['failsafe_events']} {r['failsafe_by_flag']}, event warnings {r['event_warnings']}",
        f"  loop latency p50 {_fmt(r['latency_p50_ms'], ' ms', '.2f')}, p90 {_fmt(r['latency_p90_ms'], ' ms', '.2f')}, "
        f"p99 {_fmt(r['latency_p99_ms'], ' ms', '.2f')}, max {_fmt(r['latency_max_ms'], ' ms', '.2f')}",
    ]
    others = [rid for rid in report.get("recordings_in_file", []) if rid != report.get("recording_id")]
    if others:
        lines.append(f"  (recording {report['recording_id']}; the file also holds {', '.join(others)}: --recording-id)")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    from swarm_bridge.recording import review as RV

    rec = RV.load(a.file, a.recording_id)
    report = RV.review(rec)
    if a.plot:
        d = os.path.dirname(os.path.abspath(a.plot))
        if not os.path.isdir(d):
            raise UserError(f"--plot {a.plot}: directory {d} does not exist")
        RV.plot(rec, a.plot)
        report["plot"] = a.plot
    if a.json:
        print(json.dumps(report))
    else:
        print(text_report(report))
        if a.plot:
            print(f"  figure: {a.plot}")
    if a.open:
        from swarm_bridge.recording.recorder import has_display

        if not has_display():
            print("swarm-bridge review: no display: --open ignored (copy the .rrd to a machine with a viewer)",
                  file=sys.stderr)
        else:
            exe = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
            subprocess.Popen([exe, a.file], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return 0
