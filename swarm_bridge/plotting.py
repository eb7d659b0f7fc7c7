"""The seed's figures from a simulation: 3D trajectories with the target, error norms over time.

matplotlib (the `plot` extra) is imported lazily, with the non-interactive Agg backend, so that
importing this module costs nothing and never needs a display.
Frames: positions are local NED; the 3D axes show north, east and up = -down so that the
picture is the right way up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controllers import metrics
from swarm_bridge.errors import UserError

__all__ = ["plot_simulation", "plot_series"]


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is in the test extra
        raise UserError("--plot needs matplotlib: pip install 'swarm-bridge[plot]'") from None
    return plt


def _neu(p: np.ndarray) -> np.ndarray:
    """NED (..., 3) -> plotting coordinates north, east, up."""
    return np.stack([p[..., 0], p[..., 1], -p[..., 2]], axis=-1)


def plot_series(ax, times, series: dict[str, np.ndarray], tolerance: float | None = None) -> None:
    """Error norms over time on a log axis (the seed's Fig. 3 / 5 style). Non-positive values
    (exact zeros) are clipped to 1e-16 so that they stay on the log scale."""
    for label, y in series.items():
        y = np.asarray(y, dtype=float)
        if np.all(np.isnan(y)):
            continue
        ax.semilogy(times, np.clip(y, 1e-16, None), label=label)
    if tolerance is not None:
        ax.axhline(tolerance, color="k", ls=":", lw=1, label=f"tolerance {tolerance:g}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)


def plot_simulation(result, scenario, path: str | Path, run: int = 0, title: str | None = None) -> Path:
    """Write a PNG: left, trajectories of run `run` from initial (o) to final (x) with the
    target formation (dashed edges) aligned onto the final positions by the similarity fit
    (rotation, translation, scale; what bearings cannot fix); right, max bearing error, shape
    error, distance error and cost over time. result: controllers.simulator.SimResult."""
    plt = _pyplot()
    path = Path(path)
    fig = plt.figure(figsize=(12, 5.2))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    if result.trajectory_p is not None:
        traj = result.trajectory_p[run]
    else:
        traj = np.stack([result.p0[run], result.p[run]])
    traj = _neu(traj)
    n = traj.shape[1]
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, n))
    for i in range(n):
        ax3.plot(traj[:, i, 0], traj[:, i, 1], traj[:, i, 2], color=colors[i], lw=1.0)
    ax3.scatter(traj[0, :, 0], traj[0, :, 1], traj[0, :, 2], c=colors, marker="o", s=18, label="initial")
    ax3.scatter(traj[-1, :, 0], traj[-1, :, 1], traj[-1, :, 2], c=colors, marker="x", s=30, label="final")
    # The target, moved by the best similarity onto the final positions.
    s, Q, t = metrics.similarity_fit(scenario.p_target, result.p[run])
    target = _neu(s * scenario.p_target @ Q.T + t)
    edges = np.concatenate([scenario.bearing_edges, scenario.distance_edges]).reshape(-1, 2)
    seen = set()
    for k, (i, j) in enumerate(edges):
        key = (min(i, j), max(i, j))
        if key in seen:
            continue
        seen.add(key)
        ax3.plot(*target[[i, j]].T, color="tab:red", ls="--", lw=0.8, alpha=0.7,
                 label="target (similarity fit)" if not k else None)
    ax3.set_xlabel("north [m]")
    ax3.set_ylabel("east [m]")
    ax3.set_zlabel("up [m]")
    ax3.legend(loc="upper left", fontsize=8)
    series = {"max |b - b*|": result.bearing_error[run], "shape error": result.shape_error[run], "cost": result.cost[run]}
    if len(scenario.distance_edges):
        series["max | |p_i - p_j| - d* | [m]"] = result.distance_error[run]
    plot_series(ax2, result.times, series, result.tolerance)
    fig.suptitle(title or f"{scenario.name}: {result.law}, run {run}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
