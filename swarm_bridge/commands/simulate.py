"""`swarm-bridge simulate SCENARIO`: batch-simulate a scenario with `controllers.simulator`.

Output: a human-readable summary, or with --json one JSON object as the LAST line of stdout
(keys of `controllers.metrics.summarize` + wall_time_s and the run's settings; with --runs N > 1
the aggregate of `summarize_runs`, `fraction_converged` and `per_run` lists).
Exit status: 0 whenever the simulation completed, converged or not (read `converged`); 2 on bad
input (scenario file, flags), printed as one line by the dispatcher.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

import numpy as np

from controllers import laws, simulator
from controllers.scenario import LIMITS, load_scenario
from swarm_bridge.cli_args import Parser, check_memory, check_output_file, integer, number
from swarm_bridge.errors import UserError


def _parser() -> argparse.ArgumentParser:
    ap = Parser(
        prog="swarm-bridge simulate", description=__doc__.splitlines()[0],
        epilog="Exit status: 0 when the simulation completed, converged or not (see `converged`); "
               "2 on a bad scenario file or flag.")
    ap.add_argument("scenario", help="built-in name (e.g. cube8) or path to a .toml file")
    ap.add_argument("--law", choices=sorted(laws.LAWS), help="override control.law")
    ap.add_argument("--duration", type=number(*LIMITS["duration"]), help="seconds (default: sim.duration)")
    ap.add_argument("--dt", type=number(*LIMITS["dt"]), help="integration step, seconds (default: sim.dt)")
    ap.add_argument("--runs", type=integer(1), default=1, help="initial conditions simulated together (default 1)")
    ap.add_argument("--seed", type=integer(0, 2**63 - 1), help="override initial.seed (initial conditions and sensor noise)")
    ap.add_argument("--mode", choices=simulator.MODES, default="se3",
                    help="se3: rigid bodies (default); r3s1: multirotors, yaw-only attitudes")
    ap.add_argument("--saturation", choices=simulator.SATURATIONS, default="uniform",
                    help="how control.max_speed / max_rate apply (default uniform: one factor per run)")
    ap.add_argument("--ideal", action="store_true", help="ignore [sensors]: exact, complete measurements")
    ap.add_argument("--record-every", type=integer(1), metavar="K", help="metric sample every K steps")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line of stdout")
    ap.add_argument("--plot", metavar="FILE.png", help="trajectories + error norms over time (run 0)")
    ap.add_argument("--rrd", metavar="FILE", help="log the simulation to a rerun .rrd file")
    ap.add_argument("--progress", action="store_true", help="progress bar on stderr even when it is not a TTY")
    return ap


class _Progress:
    """A one-line progress bar on stderr, redrawn at most 10 times a second."""

    def __init__(self, label: str):
        self.label = label
        self.t0 = time.perf_counter()
        self.last = -1.0

    def __call__(self, f: float) -> None:
        now = time.perf_counter()
        if f < 1.0 and now - self.last < 0.1:
            return
        self.last = now
        w = 30
        k = int(round(w * min(max(f, 0.0), 1.0)))
        sys.stderr.write(f"\r{self.label} [{'#' * k}{'.' * (w - k)}] {100 * f:5.1f}% {now - self.t0:6.1f} s")
        if f >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _clean(x: Any) -> Any:
    """JSON-safe: NaN / inf -> None, numpy scalars/arrays -> Python."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _fmt(x: float | None, spec: str = ".3g") -> str:
    return "n/a" if x is None else format(x, spec)


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    for flag in ("plot", "rrd"):  # checked before the run, and nothing is created for them
        if getattr(args, flag):
            check_output_file(getattr(args, flag), f"--{flag}")
    scenario = load_scenario(args.scenario)
    if args.seed is not None:
        scenario = scenario.with_overrides(initial_seed=args.seed)
    law = args.law or scenario.control.law
    duration = args.duration or scenario.sim.duration
    dt = args.dt or scenario.sim.dt
    steps = max(1, int(round(duration / dt)))
    if args.dt is not None and args.dt > duration:
        raise UserError(f"--dt {args.dt} is longer than the duration {duration}")
    trajectory = bool(args.plot or args.rrd) and args.runs <= 16
    check_memory(simulator.memory_estimate(args.runs, scenario.n, len(scenario.bearing_edges) + len(scenario.distance_edges),
                                           duration, dt, args.record_every, trajectory),
                 f"{args.runs} run(s) of {duration:g} s at dt {dt:g}")
    sim_log = None
    if args.rrd:
        try:
            from swarm_bridge.recording import sim_log  # noqa: F811  (lazy: pulls in rerun)
        except ImportError as e:
            raise UserError(f"--rrd: swarm_bridge.recording.sim_log is not available ({e})") from None

    show = args.progress or sys.stderr.isatty()
    progress = _Progress(f"{scenario.name} {law}") if show and steps * args.runs * scenario.n > 20_000 else None
    result = simulator.simulate_scenario(
        scenario, law=law, duration=duration, dt=dt, runs=args.runs, mode=args.mode,
        ideal_sensors=args.ideal, saturation=args.saturation, record_every=args.record_every,
        trajectory=trajectory, progress=progress,
    )
    summary = result.summary()
    out: dict[str, Any] = {
        "scenario": scenario.name, "law": law, "mode": args.mode, "n": scenario.n,
        "bearing_edges": int(len(scenario.bearing_edges)), "distance_edges": int(len(scenario.distance_edges)),
        "runs": args.runs, "dt": dt, "duration": result.steps * dt, "tolerance": result.tolerance,
        "saturation": args.saturation, "sensors": "ideal" if args.ideal else "scenario",
        "record_every": result.record_every,
    }
    out.update(summary)
    if args.plot:
        from swarm_bridge.plotting import plot_simulation

        if result.trajectory_p is None:
            # many runs: re-simulate run 0 alone with its trajectory for the figure
            result0 = simulator.simulate_scenario(
                scenario, law=law, duration=duration, dt=dt, runs=1, mode=args.mode, ideal_sensors=args.ideal,
                saturation=args.saturation, record_every=args.record_every, trajectory=True)
        else:
            result0 = result
        out["plot"] = str(plot_simulation(result0, scenario, args.plot))
    if sim_log is not None:
        sim_log.log_simulation(result, scenario, args.rrd)
        out["rrd"] = args.rrd

    if args.json:
        print(json.dumps(_clean(out)))
    else:
        print(_human(out))
    return 0


def _human(o: dict[str, Any]) -> str:
    runs = o["runs"]
    lines = [
        f"{o['scenario']}: law {o['law']} ({o['mode']}), {o['n']} agents, {o['bearing_edges']} bearing + "
        f"{o['distance_edges']} distance edges; {o['steps']} steps of {o['dt']:g} s ({o['duration']:g} s)"
        + (f", {runs} runs" if runs > 1 else ""),
    ]
    tol = o["tolerance"]
    if runs > 1:
        ttc = [t for t in o["per_run"]["time_to_converge"] if t is not None]
        lines.append(f"converged: {o['fraction_converged'] * 100:.1f} % of runs (max |b - b*| < {tol:g} at the end)"
                     + (f"; time to converge min/median/max {min(ttc):.2f} / {float(np.median(ttc)):.2f} / "
                        f"{max(ttc):.2f} s" if ttc else ""))
        lines.append("worst run: " + _errors(o))
    else:
        when = f", first below {tol:g} at t = {o['time_to_converge']:.2f} s" if o["time_to_converge"] is not None else ""
        lines.append(f"converged: {'yes' if o['converged'] else 'no'} (max |b - b*| < {tol:g} at the end){when}")
        lines.append("final: " + _errors(o))
    target = f" (target {o['scale_target']:.4g} m)" if o.get("scale_target") is not None else ""
    lines.append(f"scale (Eq. 19): {o['scale_initial']:.4g} -> {o['scale_final']:.4g} m{target}"
                 f"{' (mean over runs)' if runs > 1 else ''}; centroid drift {_fmt(o['centroid_drift'])} m")
    lines.append(f"wall time {o['wall_time_s']:.2f} s")
    for key in ("plot", "rrd"):
        if key in o:
            lines.append(f"wrote {o[key]}")
    return "\n".join(lines)


def _errors(o: dict[str, Any]) -> str:
    return (f"max |b - b*| {_fmt(o['bearing_error'])}, shape error {_fmt(o['shape_error'])}, "
            f"distance error {_fmt(o['distance_error'])} m, cost {_fmt(o['cost'])}")
