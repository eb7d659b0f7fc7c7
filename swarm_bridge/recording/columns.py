"""The column writers of every recording: `writer(rec, path, idx, **columns)` with `idx` the index
columns of its rows (`time_columns`), and `Columns`, which buffers rows per (writer, entity) and
writes each as one `send_columns` call.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
import rerun as rr

from controllers import so3

from .layout import AXIS_LENGTH_M, BEFORE_POSE, COLOR_LABEL, ERROR_NAMES, RADIUS_LABEL, SIM_TIME, WALL_TIME


# Every writer is `writer(rec, path, idx, **columns)`, `idx` the index columns of its rows from
# `time_columns`. `Columns` buffers rows per (writer, entity) and writes each as one call.

def time_columns(t_sim, t_wall=None) -> list[rr.TimeColumn]:
    """sim_time (duration, s) and, if given, wall_time (timestamp, unix s) index columns."""
    cols = [rr.TimeColumn(SIM_TIME, duration=np.asarray(t_sim, dtype=float))]
    if t_wall is not None:
        cols.append(rr.TimeColumn(WALL_TIME, timestamp=np.asarray(t_wall, dtype=float)))
    return cols


def send_poses(rec: rr.RecordingStream, path: str, idx, p_ned: np.ndarray, q_ned_body_wxyz: np.ndarray) -> None:
    """Pose rows: p_ned (T, 3) metres, q_ned_body_wxyz (T, 4) w, x, y, z body -> NED.

    Rerun takes x, y, z, w: this is where the project's w-first quaternions are converted.
    """
    q_xyzw = so3.quat_wxyz_to_xyzw(np.asarray(q_ned_body_wxyz, dtype=float).reshape(-1, 4))
    rec.send_columns(
        path, indexes=idx,
        columns=rr.Transform3D.columns(translation=np.asarray(p_ned, float).reshape(-1, 3), quaternion=q_xyzw),
    )


def send_first_pose(rec: rr.RecordingStream, path: str, idx, labels: Sequence[str]) -> None:
    """The agent's axes and label, one row each at its first pose time (body origin)."""
    T = len(labels)
    cols = [*rr.TransformAxes3D.columns(axis_length=np.full(T, AXIS_LENGTH_M, np.float32)),
            *rr.Points3D.columns(positions=np.zeros((T, 3)), labels=list(labels), radii=np.full(T, RADIUS_LABEL),
                                 colors=np.tile(np.asarray(COLOR_LABEL, np.uint8), (T, 1)))]
    rec.send_columns(path, indexes=idx, columns=cols)


def send_scalars(rec: rr.RecordingStream, path: str, idx, values: np.ndarray) -> None:
    """(T,) or (T, k) float64 values -> one Scalars row per time (k series per row)."""
    v = np.asarray(values, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=v))


def _unit_lists(values: Any):
    """(T,) values -> an arrow list<T> array with one value per row (what AnyValues stores).

    Built from offsets 0..T directly: AnyValues.columns would wrap every value in a Python list
    first (a Python object per value and row)."""
    import pyarrow as pa

    if isinstance(values, np.ndarray) and values.dtype.kind in "fiub":
        flat = pa.array(values)
    else:
        flat = pa.array(list(values), type=pa.string())
    return pa.ListArray.from_arrays(pa.array(np.arange(len(flat) + 1, dtype=np.int32)), flat)


def send_record(rec: rr.RecordingStream, path: str, idx, /, **fields: Any) -> None:
    """AnyValues rows: each field a (T,) array (float64, int or str), stored without loss."""
    cols = rr.AnyValues.columns(**{k: _unit_lists(v) for k, v in fields.items()})
    rec.send_columns(path, indexes=idx, columns=cols)


def send_arrows(rec: rr.RecordingStream, path: str, idx, vectors: np.ndarray, counts: np.ndarray) -> None:
    """Arrow rows from the entity's origin: vectors (sum(counts), 3) concatenated; row k holds counts[k]."""
    vectors = np.asarray(vectors, float).reshape(-1, 3)
    cols = rr.Arrows3D.columns(vectors=vectors)
    rec.send_columns(path, indexes=idx, columns=cols.partition(np.asarray(counts, int)))


def send_vectors_before_pose(rec: rr.RecordingStream, path: str, idx, vectors: np.ndarray, counts: np.ndarray) -> None:
    """Arrow rows kept but not drawn: AnyValues BEFORE_POSE, row k = counts[k] vectors flat (x, y, z)."""
    import pyarrow as pa

    flat = pa.array(np.asarray(vectors, float).reshape(-1))
    offsets = np.r_[0, np.cumsum(3 * np.asarray(counts, np.int64))].astype(np.int32)
    rec.send_columns(path, indexes=idx,
                     columns=rr.AnyValues.columns(**{BEFORE_POSE: pa.ListArray.from_arrays(pa.array(offsets), flat)}))


def send_strips(rec: rr.RecordingStream, path: str, idx, strips: Sequence[Sequence[np.ndarray]]) -> None:
    """LineStrips3D rows: strips[k] = the list of (L, 3) strips at row k."""
    flat = [np.asarray(s, float).reshape(-1, 3) for row in strips for s in row]
    counts = np.array([len(row) for row in strips], dtype=int)
    cols = rr.LineStrips3D.columns(strips=flat)
    rec.send_columns(path, indexes=idx, columns=cols.partition(counts))


def send_points(rec: rr.RecordingStream, path: str, idx, points: np.ndarray, counts: np.ndarray,
                labels: Sequence[str] | None = None) -> None:
    """Points3D rows: points (sum(counts), 3) concatenated."""
    pts = np.asarray(points, float).reshape(-1, 3)
    kw: dict[str, Any] = {}
    if labels is not None:
        kw["labels"] = list(labels)
    cols = rr.Points3D.columns(positions=pts, **kw)
    rec.send_columns(path, indexes=idx, columns=cols.partition(np.asarray(counts, int)))


def send_text(rec: rr.RecordingStream, path: str, idx, texts: Sequence[str], levels: Sequence[str]) -> None:
    rec.send_columns(path, indexes=idx, columns=rr.TextLog.columns(text=list(texts), level=list(levels)))


def log10_errors(errors: np.ndarray, tolerance: float | None) -> np.ndarray:
    """(T, 4) errors in ERROR_NAMES order -> (T, 5) log10 values plus log10 tolerance; NaN where <= 0."""
    e = np.asarray(errors, float).reshape(-1, len(ERROR_NAMES))
    tol = np.full((len(e), 1), np.nan if tolerance is None else float(tolerance))
    v = np.concatenate([e, tol], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(v) & (v > 0), np.log10(np.where(v > 0, v, 1.0)), np.nan)


class Columns:
    """Rows buffered per (writer, entity), written as one `send_columns` per entity by `write`.

    Each `add` gives the rows' times and the writer's keyword columns: numpy arrays (rows, or
    flat values with a `counts` column) or lists, concatenated in arrival order on write. One
    chunk per entity per write keeps the file small: every chunk carries its schema whatever its
    rows."""

    def __init__(self) -> None:
        self._parts: dict[tuple[Callable, str], list[tuple[np.ndarray, np.ndarray | None, dict]]] = {}
        self.rows = 0

    def add(self, writer: Callable, path: str, t_sim, t_wall, /, **cols: Any) -> None:
        t = np.atleast_1d(np.asarray(t_sim, float))
        tw = None if t_wall is None else np.atleast_1d(np.asarray(t_wall, float))
        self._parts.setdefault((writer, path), []).append((t, tw, cols))
        self.rows += len(t)

    def __len__(self) -> int:
        return self.rows

    def write(self, rec: rr.RecordingStream) -> int:
        """Send everything buffered to `rec`; returns the number of rows."""
        parts, self._parts = self._parts, {}
        rows, self.rows = self.rows, 0
        for (writer, path), pieces in parts.items():
            t = np.concatenate([p[0] for p in pieces])
            tws = [p[1] for p in pieces]
            tw = None if any(x is None for x in tws) else np.concatenate(tws)
            cols: dict[str, Any] = {}
            for name in pieces[0][2]:
                vals = [p[2][name] for p in pieces]
                if isinstance(vals[0], np.ndarray):
                    cols[name] = np.concatenate(vals) if len(vals) > 1 else vals[0]
                else:
                    cols[name] = [x for v in vals for x in v]
            writer(rec, path, time_columns(t, tw), **cols)
        return rows


# ---------------------------------------------------------------- geometry helpers
