"""Formation graph: n agents, directed bearing edges E_B (i measures j), distance edges E_D.

The seed's incidence matrices, for the directed bearing edges k = (i, j):
    E   (n, m): E[i, k] = +1 (tail, the measurer), E[j, k] = -1 (head)
    E_o (n, m): E_o[i, k] = +1 (tail only): the "outgoing" incidence
so that (E^T kron I_3) p stacks p_i - p_j. Distance edges are unordered pairs (i, j) with the
same sign convention (`distance_incidence`).

Neighbour index arrays in CSR form: agent a's outgoing bearing edges are
`out_edges[out_ptr[a]:out_ptr[a + 1]]` (edge ids, ascending), their heads `out_neighbors(a)`;
likewise `in_ptr` / `in_edges` / `in_neighbors` for the edges that measure a.

Validation (`FormationGraph.from_edges`) raises ValueError with one line naming the problem:
ids out of range, non-integer ids, self-loops, duplicate edges (a distance edge is unordered, so
(i, j) and (j, i) are duplicates), and, given target positions, coincident agents on an edge.
scenario.py validates files with the same rules; this class is for programmatic use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FormationGraph"]


def _as_edges(edges, what: str, n: int) -> np.ndarray:
    if edges is None:
        return np.zeros((0, 2), dtype=np.intp)
    a = np.asarray(edges)
    if a.size == 0:
        return np.zeros((0, 2), dtype=np.intp)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{what}: expected shape (m, 2), got {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        if not np.issubdtype(a.dtype, np.floating) or not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise ValueError(f"{what}: agent ids must be integers")
    a = a.astype(np.intp)
    bad = np.flatnonzero((a < 0).any(axis=1) | (a >= n).any(axis=1))
    if len(bad):
        raise ValueError(f"{what}[{bad[0]}] = {a[bad[0]].tolist()}: agent id out of range [0, {n})")
    loops = np.flatnonzero(a[:, 0] == a[:, 1])
    if len(loops):
        raise ValueError(f"{what}[{loops[0]}] = {a[loops[0]].tolist()}: self-loop")
    return a


def _first_duplicate(keys: np.ndarray) -> tuple[int, int] | None:
    """Indices (first, repeat) of the first repeated key, or None."""
    order = np.argsort(keys, kind="stable")
    s = keys[order]
    dup = np.flatnonzero(s[1:] == s[:-1])
    if len(dup) == 0:
        return None
    a, b = sorted((int(order[dup[0]]), int(order[dup[0] + 1])))
    return a, b


def _csr(n: int, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(owner, kind="stable").astype(np.intp)
    ptr = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(owner, minlength=n), out=ptr[1:])
    return ptr, order


@dataclass(frozen=True, eq=False)
class FormationGraph:
    """n agents; bearing_edges (m, 2) int, i measures j; distance_edges (k, 2) int.

    Build with `from_edges` (validated) or `from_scenario`. Arrays are read-only.
    """

    n: int
    bearing_edges: np.ndarray
    distance_edges: np.ndarray
    out_ptr: np.ndarray
    out_edges: np.ndarray
    in_ptr: np.ndarray
    in_edges: np.ndarray

    @classmethod
    def from_edges(cls, n: int, bearing_edges, distance_edges=None, p_target=None) -> "FormationGraph":
        """Validated constructor; p_target (n, 3) optional, to reject coincident agents on an edge."""
        if int(n) != n or n < 1:
            raise ValueError(f"n: expected a positive integer, got {n!r}")
        n = int(n)
        be = _as_edges(bearing_edges, "bearing_edges", n)
        de = _as_edges(distance_edges, "distance_edges", n)
        d = _first_duplicate(be[:, 0] * n + be[:, 1])
        if d is not None:
            raise ValueError(f"bearing_edges[{d[1]}] = {be[d[1]].tolist()}: duplicate of bearing_edges[{d[0]}]")
        lo, hi = np.minimum(de[:, 0], de[:, 1]), np.maximum(de[:, 0], de[:, 1])
        d = _first_duplicate(lo * n + hi)
        if d is not None:
            raise ValueError(f"distance_edges[{d[1]}] = {de[d[1]].tolist()}: duplicate of distance_edges[{d[0]}] "
                             "(distance edges are unordered)")
        if p_target is not None:
            p = np.asarray(p_target, dtype=float)
            if p.shape != (n, 3):
                raise ValueError(f"p_target: expected shape ({n}, 3), got {p.shape}")
            for what, e in (("bearing_edges", be), ("distance_edges", de)):
                r = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
                bad = np.flatnonzero(r <= 1e-9 * max(1.0, float(np.abs(p).max())))
                if len(bad):
                    i, j = e[bad[0]]
                    raise ValueError(f"{what}[{bad[0]}] = {[int(i), int(j)]}: agents {i} and {j} have coincident target positions")
        return cls._build(n, be, de)

    @classmethod
    def from_scenario(cls, scenario) -> "FormationGraph":
        """From a loaded `controllers.scenario.Scenario` (already validated by the loader)."""
        return cls.from_edges(scenario.n, scenario.bearing_edges, scenario.distance_edges, scenario.p_target)

    @classmethod
    def _build(cls, n: int, be: np.ndarray, de: np.ndarray) -> "FormationGraph":
        out_ptr, out_edges = _csr(n, be[:, 0])
        in_ptr, in_edges = _csr(n, be[:, 1])
        arrays = [be, de, out_ptr, out_edges, in_ptr, in_edges]
        for a in arrays:
            a.flags.writeable = False
        return cls(n, *arrays)

    @property
    def m_bearing(self) -> int:
        return int(self.bearing_edges.shape[0])

    @property
    def m_distance(self) -> int:
        return int(self.distance_edges.shape[0])

    @staticmethod
    def _incidence(n: int, e: np.ndarray, heads: bool) -> np.ndarray:
        E = np.zeros((n, len(e)))
        k = np.arange(len(e))
        E[e[:, 0], k] = 1.0
        if heads:
            E[e[:, 1], k] = -1.0
        return E

    @property
    def incidence(self) -> np.ndarray:
        """E (n, m): +1 at the tail i, -1 at the head j of bearing edge k = (i, j)."""
        return self._incidence(self.n, self.bearing_edges, True)

    @property
    def incidence_out(self) -> np.ndarray:
        """E_o (n, m): +1 at the tail i only."""
        return self._incidence(self.n, self.bearing_edges, False)

    @property
    def distance_incidence(self) -> np.ndarray:
        """(n, k): +1 at distance_edges[:, 0], -1 at distance_edges[:, 1]."""
        return self._incidence(self.n, self.distance_edges, True)

    def out_edge_ids(self, a: int) -> np.ndarray:
        """Ids of the bearing edges measured by agent a (a is the tail)."""
        return self.out_edges[self.out_ptr[a] : self.out_ptr[a + 1]]

    def in_edge_ids(self, a: int) -> np.ndarray:
        """Ids of the bearing edges that measure agent a (a is the head)."""
        return self.in_edges[self.in_ptr[a] : self.in_ptr[a + 1]]

    def out_neighbors(self, a: int) -> np.ndarray:
        """Agents j that a measures: heads of a's outgoing bearing edges."""
        return self.bearing_edges[self.out_edge_ids(a), 1]

    def in_neighbors(self, a: int) -> np.ndarray:
        """Agents j that measure a: tails of the bearing edges (j, a)."""
        return self.bearing_edges[self.in_edge_ids(a), 0]

    def distance_neighbors(self, a: int) -> np.ndarray:
        """Agents sharing a distance edge with a (either end)."""
        de = self.distance_edges
        return np.concatenate([de[de[:, 0] == a, 1], de[de[:, 1] == a, 0]])
