"""`swarm-bridge rigidity SCENARIO`: infinitesimal rigidity of a scenario's target formation.

Rank of the closed-form rigidity matrix (controllers.rigidity) against 6n - 7 (SE(3), bearings
only), 6n - 6 (with a distance), 4n - 5 / 4n - 4 (R^3 x S^1, --setting r3s1); the flexible
motions beyond the trivial ones and which agents they move; with --minimal a greedy irredundant
edge set of the same rank. --json prints one JSON object as the last line of stdout.
Exit 0 whatever the verdict (read `infinitesimally_rigid`); 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from controllers.scenario import load_scenario
from swarm_bridge.cli_args import Parser


def _parser() -> argparse.ArgumentParser:
    ap = Parser(prog="swarm-bridge rigidity", description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="built-in name (e.g. cube8) or path to a .toml file")
    ap.add_argument("--setting", choices=("se3", "r3s1"), default="se3",
                    help="se3: rigid bodies (default); r3s1: multirotors, yaw-only attitudes")
    ap.add_argument("--minimal", action="store_true", help="also suggest an irredundant edge set of the same rank")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line of stdout")
    return ap


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    scenario = load_scenario(args.scenario)
    from controllers.rigidity import rigidity_report  # lazy: only this command needs it

    rep = rigidity_report(scenario, setting=args.setting, minimal=args.minimal)
    out: dict[str, Any] = {"scenario": scenario.name}
    out.update(rep)
    if args.json:
        print(json.dumps(out))
    else:
        print(_human(out))
    return 0


def _human(o: dict[str, Any]) -> str:
    verdict = "infinitesimally rigid" if o["infinitesimally_rigid"] else "NOT infinitesimally rigid"
    lines = [
        f"{o['scenario']}: {o['n']} agents, {o['m_bearing']} bearing + {o['m_distance']} distance edges, "
        f"setting {o['setting']}",
        f"rank {o['rank']} of {o['required_rank']} required: {verdict}",
    ]
    flex = o.get("flexible_motions") or []
    if flex:
        lines.append(f"{len(flex)} flexible motion(s) beyond the {o.get('trivial_motions', '?')} trivial ones:")
        for k, f in enumerate(flex[:20]):
            lines.append(f"  motion {k}: moves agents {', '.join(map(str, f['agents']))}")
        if len(flex) > 20:
            lines.append(f"  ... {len(flex) - 20} more (see --json)")
    if "minimal_bearing_edges" in o:
        mb, md = o["minimal_bearing_edges"], o["minimal_distance_edges"]
        lines.append(f"irredundant edge set of rank {o['minimal_rank']}: {len(mb)} bearing + {len(md)} distance edges")
        lines.append(f"  bearing_edges = {mb}")
        if md:
            lines.append(f"  distance_edges = {md}")
    return "\n".join(lines)
