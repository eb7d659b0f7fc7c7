"""Edge-array helpers of the stacked law kernels: component-major gathers, checked edge lists, and
a per-thread scratch workspace for edge-sized temporaries (internal only: every array the laws
return is fresh, so they stay pure).
"""

from __future__ import annotations

import threading

import numpy as np


# Layout rules of the kernels (the bench numbers are in `swarm-bridge bench` / tests/bench/bench_laws.py):
# - Per-edge arithmetic runs on component-major arrays (3, m), one contiguous row per x, y, z,
#   where every numpy operation is a plain 1-D loop; rows are gathered with np.take on (n, 3) /
#   (n, 9) stacks using contiguous index arrays (np.take with a strided index is far slower).
# - The per-agent sums are one np.bincount per component over the concatenation of every edge
#   term (tail, head, rotation, distance) into disjoint bins, and one einsum rotates all sums
#   into the body frames.
# - Edge-sized temporaries (80-800 kB) live in a per-thread scratch workspace: freshly allocated
#   arrays of that size come from mmap / a trimmed heap and cost a page fault per 4 kB on every
#   call. The workspace is internal scratch only: every result returned is a fresh array, and
#   the functions stay pure.

_TLS = threading.local()
_NO_IDS = np.zeros(0, dtype=np.intp)
_NO_VEC = np.zeros((3, 0))


def _buf(name: str, shape: tuple[int, ...], dtype=float) -> np.ndarray:
    """Per-thread scratch array `name` of `shape` (contents undefined). Grows, never shrinks.
    Small requests (< 16k elements, which malloc serves without page faults) get np.empty."""
    size = 1
    for d in shape:
        size *= d
    if size < 16384:
        return np.empty(shape, dtype=dtype)
    try:
        pool = _TLS.pool
    except AttributeError:
        pool = _TLS.pool = {}
    a = pool.get(name)
    if a is None or a.size < size or a.dtype != dtype:
        a = pool[name] = np.empty(size, dtype=dtype)
    return a[:size].reshape(shape)


def _matTvec(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(..., 3, 3)^T @ (..., 3) -> (..., 3)."""
    return np.einsum("...ji,...j->...i", M, x)


def _gather(R: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """R[idx] for (n, 3, 3) stacks; np.take on the flattened rows is ~3x faster than fancy indexing."""
    return np.take(R.reshape(-1, 9), idx, axis=0).reshape(-1, 3, 3)


def _edges(e: np.ndarray | None) -> np.ndarray:
    if e is None:
        return np.zeros((0, 2), dtype=np.intp)
    e = np.asarray(e)
    if e.dtype != np.intp:
        e = e.astype(np.intp)
    return e.reshape(-1, 2)


def _check_ids(e: np.ndarray, n: int, what: str) -> None:
    if len(e) and (int(e.min()) < 0 or int(e.max()) >= n):
        raise IndexError(f"{what}: agent id out of range [0, {n})")


def _ends(e: np.ndarray | None, n: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Contiguous tail and head index arrays, checked to lie in [0, n) (the gathers below use
    mode="clip", which would otherwise clamp a bad id silently)."""
    e = _edges(e)
    _check_ids(e, n, what)
    return np.ascontiguousarray(e[:, 0]), np.ascontiguousarray(e[:, 1])


def _rows(name: str, x: np.ndarray, idx: np.ndarray, width: int) -> np.ndarray:
    """x[idx] for an (n, width) float array into scratch `name`: (len(idx), width)."""
    return x.take(idx, axis=0, out=_buf(name, (idx.shape[0], width)), mode="clip")


def _transpose(name: str, x: np.ndarray) -> np.ndarray:
    """(m, c) -> contiguous (c, m) in scratch `name`."""
    out = _buf(name, x.shape[::-1])
    np.copyto(out, x.T)
    return out


def _rel(name: str, p: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """u = p_i - p_j per edge, component-major (3, m), in scratch `name`."""
    pi = _rows("rel_i", p, i, 3)
    np.subtract(pi, _rows("rel_j", p, j, 3), out=pi)
    return _transpose(name, pi)
