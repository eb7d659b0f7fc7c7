"""Formation metrics: stateless functions of positions, attitudes and the scenario's edges.

Every function takes arrays with any leading (batch) axes:
    p (..., n, 3) world NED positions [m], R (..., n, 3, 3) attitudes body FRD -> NED,
    bearing_edges (m, 2) int (i measures j), bearing_targets (m, 3) b*_ij in the body frame of i,
    distance_edges (k, 2) int, distance_targets (k,) d*_ij [m], p_target (n, 3) [m],
and returns one value per leading index (shape `...`).

The simulator, the rehearsal monitor and the .rrd review all call `summarize` on their series,
so the three report identically for the same data. Definitions (docs/theory.md notation):
    bearing_error  = max_{(i,j) in E_B} |b_ij - b*_ij|,  b_ij = R_i^T (p_i - p_j) / |p_i - p_j|
    distance_error = max_{(i,j) in E_D} | |p_i - p_j| - d*_ij |   (0 when E_D is empty)
    cost           = 1/2 sum_{E_B} |b - b*|^2 + 1/2 sum_{E_D} (r^2/2 - d*^2/2)^2
    centroid       = c = 1/n sum_i p_i
    scale          = s = sqrt(1/n sum_i |p_i - c|^2)            (the seed's Eq. 19)
    shape_error    = similarity-Procrustes residual of p fitted onto p*, see `shape_error`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "bearings",
    "bearing_errors",
    "max_bearing_error",
    "distance_error",
    "cost",
    "centroid",
    "scale",
    "similarity_fit",
    "shape_error",
    "evaluate",
    "summarize",
    "summarize_runs",
    "SUMMARY_KEYS",
]

SUMMARY_KEYS = ("converged", "time_to_converge", "bearing_error", "distance_error", "cost",
                "shape_error", "scale_initial", "scale_final", "centroid_drift", "steps")


def _edges(e) -> np.ndarray:
    if e is None:
        return np.zeros((0, 2), dtype=np.intp)
    return np.asarray(e, dtype=np.intp).reshape(-1, 2)


def bearings(p: np.ndarray, R: np.ndarray, bearing_edges) -> tuple[np.ndarray, np.ndarray]:
    """b_ij = R_i^T (p_i - p_j) / r_ij (body of i) and r_ij. -> (b (..., m, 3), r (..., m))."""
    p = np.asarray(p, dtype=float)
    R = np.asarray(R, dtype=float)
    e = _edges(bearing_edges)
    u = np.take(p, e[:, 0], axis=-2) - np.take(p, e[:, 1], axis=-2)
    r = np.sqrt(np.einsum("...k,...k->...", u, u))
    # Coincident agents (r = 0) have no bearing: leave it NaN rather than divide 0/0 silently.
    with np.errstate(invalid="ignore", divide="ignore"):
        pbar = u / r[..., None]
    b = np.einsum("...ji,...j->...i", np.take(R, e[:, 0], axis=-3), pbar)
    return b, r


def bearing_errors(p, R, bearing_edges, bearing_targets) -> np.ndarray:
    """|b_ij - b*_ij| per edge. -> (..., m)."""
    b, _ = bearings(p, R, bearing_edges)
    d = b - np.asarray(bearing_targets, dtype=float)
    return np.sqrt(np.einsum("...k,...k->...", d, d))


def max_bearing_error(p, R, bearing_edges, bearing_targets) -> np.ndarray:
    """max_{E_B} |b_ij - b*_ij| -> (...). 0 when there are no bearing edges."""
    err = bearing_errors(p, R, bearing_edges, bearing_targets)
    if err.shape[-1] == 0:
        return np.zeros(err.shape[:-1])
    return err.max(axis=-1)


def distance_error(p, distance_edges, distance_targets) -> np.ndarray:
    """max_{E_D} | |p_i - p_j| - d*_ij | [m] -> (...). 0 when there are no distance edges."""
    p = np.asarray(p, dtype=float)
    e = _edges(distance_edges)
    if len(e) == 0:
        return np.zeros(p.shape[:-2])
    u = np.take(p, e[:, 0], axis=-2) - np.take(p, e[:, 1], axis=-2)
    r = np.sqrt(np.einsum("...k,...k->...", u, u))
    return np.abs(r - np.asarray(distance_targets, dtype=float)).max(axis=-1)


def cost(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None) -> np.ndarray:
    """phi = 1/2 sum_{E_B} |b - b*|^2 + 1/2 sum_{E_D} (r^2/2 - d*^2/2)^2 (no gains) -> (...)."""
    b, _ = bearings(p, R, bearing_edges)
    d = b - np.asarray(bearing_targets, dtype=float)
    phi = 0.5 * np.einsum("...mk,...mk->...", d, d)
    e = _edges(distance_edges)
    if len(e):
        p = np.asarray(p, dtype=float)
        u = np.take(p, e[:, 0], axis=-2) - np.take(p, e[:, 1], axis=-2)
        dstar = np.asarray(distance_targets, dtype=float)
        z = 0.5 * np.einsum("...k,...k->...", u, u) - 0.5 * dstar * dstar
        phi = phi + 0.5 * np.sum(z * z, axis=-1)
    return phi


def centroid(p) -> np.ndarray:
    """c = 1/n sum_i p_i -> (..., 3)."""
    return np.asarray(p, dtype=float).mean(axis=-2)


def scale(p) -> np.ndarray:
    """The seed's Eq. (19): s = sqrt(1/n sum_i |p_i - c|^2) [m] -> (...)."""
    p = np.asarray(p, dtype=float)
    x = p - p.mean(axis=-2, keepdims=True)
    return np.sqrt(np.einsum("...nk,...nk->...", x, x) / p.shape[-2])


def similarity_fit(x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama 1991) mapping point set x onto y.

    Finds s > 0, Q in SO(3) (no reflection), t minimizing sum_i |s Q x_i + t - y_i|^2.
    x (..., n, 3), y (..., n, 3) or (n, 3). -> (s (...), Q (..., 3, 3), t (..., 3)).
    With X, Y the centred sets and X^T Y = U S V^T (SVD of the 3x3 cross-covariance),
    Q = V D U^T, D = diag(1, 1, sign det(V U^T)), s = tr(S D) / |X|^2, t = ybar - s Q xbar.
    """
    x = np.asarray(x, dtype=float)
    y = np.broadcast_to(np.asarray(y, dtype=float), x.shape)
    xbar = x.mean(axis=-2, keepdims=True)
    ybar = y.mean(axis=-2, keepdims=True)
    X, Y = x - xbar, y - ybar
    H = np.swapaxes(X, -1, -2) @ Y  # X^T Y (3 x 3)
    U, S, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(S.shape)
    D[..., 2] = d
    Q = (V * D[..., None, :]) @ np.swapaxes(U, -1, -2)  # V D U^T
    xx = np.einsum("...nk,...nk->...", X, X)
    # Degenerate x (all agents coincident): no scale can be fitted; s = 0 maps x to ybar.
    s = np.where(xx > 0, np.sum(S * D, axis=-1) / np.where(xx > 0, xx, 1.0), 0.0)
    t = ybar[..., 0, :] - s[..., None] * (xbar @ np.swapaxes(Q, -1, -2))[..., 0, :]
    return s, Q, t


def shape_error(p, p_target) -> np.ndarray:
    """Normalized similarity-Procrustes residual of the positions against the target -> (...).

        shape_error = sqrt( min_{s>0, Q in SO(3), t} sum_i |s Q p_i + t - p*_i|^2
                            / sum_i |p*_i - c*|^2 )
    i.e. the RMS distance of the best rotated, translated and scaled copy of p from p*,
    divided by the target's RMS radius (the scale of Eq. 19). It is 0 exactly when p equals
    p* up to translation, rotation and scale (what body-frame bearings can fix), at most 1,
    and dimensionless. The residual is evaluated explicitly (not via the closed-form
    |Y|^2 - tr(SD)^2/|X|^2, which cancels catastrophically near 0).
    """
    p = np.asarray(p, dtype=float)
    y = np.broadcast_to(np.asarray(p_target, dtype=float), p.shape)
    s, Q, t = similarity_fit(p, y)
    fitted = s[..., None, None] * (p @ np.swapaxes(Q, -1, -2)) + t[..., None, :]  # s Q p_i + t
    d = fitted - y
    Y = y - y.mean(axis=-2, keepdims=True)
    return np.sqrt(np.einsum("...nk,...nk->...", d, d) / np.einsum("...nk,...nk->...", Y, Y))


def evaluate(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None,
             p_target=None) -> dict[str, np.ndarray]:
    """All per-sample metrics at once: bearing_error, distance_error, cost, shape_error, scale,
    centroid (..., 3). shape_error is NaN when p_target is None."""
    p = np.asarray(p, dtype=float)
    b, _ = bearings(p, R, bearing_edges)
    diff = b - np.asarray(bearing_targets, dtype=float)
    err2 = np.einsum("...k,...k->...", diff, diff)
    out = {
        "bearing_error": np.sqrt(err2.max(axis=-1)) if err2.shape[-1] else np.zeros(p.shape[:-2]),
        "distance_error": distance_error(p, distance_edges, distance_targets),
        "cost": 0.5 * err2.sum(axis=-1),
        "shape_error": shape_error(p, p_target) if p_target is not None else np.full(p.shape[:-2], np.nan),
        "scale": scale(p),
        "centroid": centroid(p),
    }
    e = _edges(distance_edges)
    if len(e):
        u = np.take(p, e[:, 0], axis=-2) - np.take(p, e[:, 1], axis=-2)
        dstar = np.asarray(distance_targets, dtype=float)
        z = 0.5 * np.einsum("...k,...k->...", u, u) - 0.5 * dstar * dstar
        out["cost"] = out["cost"] + 0.5 * np.sum(z * z, axis=-1)
    return out


def _f(x) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def summarize(times, bearing_error, distance_error, cost, shape_error, scale, centroid,
              tolerance: float, steps: int | None = None, scale_target: float | None = None) -> dict[str, Any]:
    """Summary of one run's metric series (all 1-D over time, centroid (T, 3)).

    Keys (values are plain Python numbers, JSON-ready):
      converged         final bearing_error < tolerance
      time_to_converge  first times[k] with bearing_error[k] < tolerance, None if never
                        (resolution = the sampling interval of the series)
      bearing_error, distance_error, cost, shape_error   final values (shape_error None if NaN)
      scale_initial, scale_final                         first / last scale (Eq. 19) [m]
      centroid_drift    max_k |centroid[k] - centroid[0]| [m]
      steps             integration steps (default: len(times) - 1)
      scale_target      only when given: the target formation's scale [m]
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    be = np.asarray(bearing_error, dtype=float).reshape(-1)
    if len(t) == 0 or len(be) != len(t):
        raise ValueError(f"summarize: need equal, non-empty series (times {len(t)}, bearing_error {len(be)})")
    c = np.asarray(centroid, dtype=float).reshape(-1, 3)
    below = np.flatnonzero(be < tolerance)
    out: dict[str, Any] = {
        "converged": bool(be[-1] < tolerance),
        "time_to_converge": float(t[below[0]]) if len(below) else None,
        "bearing_error": _f(be[-1]),
        "distance_error": _f(np.asarray(distance_error, dtype=float).reshape(-1)[-1]),
        "cost": _f(np.asarray(cost, dtype=float).reshape(-1)[-1]),
        "shape_error": _f(np.asarray(shape_error, dtype=float).reshape(-1)[-1]),
        "scale_initial": _f(np.asarray(scale, dtype=float).reshape(-1)[0]),
        "scale_final": _f(np.asarray(scale, dtype=float).reshape(-1)[-1]),
        "centroid_drift": float(np.max(np.linalg.norm(c - c[0], axis=1))),
        "steps": int(len(t) - 1 if steps is None else steps),
    }
    if scale_target is not None:
        out["scale_target"] = float(scale_target)
    return out


def summarize_runs(times, bearing_error, distance_error, cost, shape_error, scale, centroid,
                   tolerance: float, steps: int | None = None, scale_target: float | None = None) -> dict[str, Any]:
    """Summary of many runs: series (runs, T), centroid (runs, T, 3).

    Returns the keys of `summarize` aggregated over runs (converged: all runs converged;
    time_to_converge: the slowest run's, None if any never converged; errors: the worst run's;
    scale_*: the mean; centroid_drift: the max), plus `runs`, `fraction_converged` and
    `per_run`: a dict of per-run lists for every key of `summarize`.
    """
    be = np.atleast_2d(np.asarray(bearing_error, dtype=float))
    runs = be.shape[0]
    cen = np.asarray(centroid, dtype=float).reshape(runs, -1, 3)
    series = [np.atleast_2d(np.asarray(a, dtype=float)) for a in (distance_error, cost, shape_error, scale)]
    each = [summarize(times, be[r], series[0][r], series[1][r], series[2][r], series[3][r], cen[r],
                      tolerance, steps, scale_target) for r in range(runs)]
    per_run = {k: [s[k] for s in each] for k in each[0]}

    def worst(key):
        vals = [v for v in per_run[key] if v is not None]
        return max(vals) if vals else None

    ttc = per_run["time_to_converge"]
    out: dict[str, Any] = {
        "converged": all(per_run["converged"]),
        "time_to_converge": None if any(v is None for v in ttc) else max(ttc),
        "bearing_error": worst("bearing_error"),
        "distance_error": worst("distance_error"),
        "cost": worst("cost"),
        "shape_error": worst("shape_error"),
        "scale_initial": float(np.mean(per_run["scale_initial"])),
        "scale_final": float(np.mean(per_run["scale_final"])),
        "centroid_drift": worst("centroid_drift"),
        "steps": each[0]["steps"],
        "runs": runs,
        "fraction_converged": float(np.mean(per_run["converged"])),
    }
    if scale_target is not None:
        out["scale_target"] = float(scale_target)
    out["per_run"] = per_run
    return out
