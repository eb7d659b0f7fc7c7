"""Per-agent form of the formation laws: agent i's velocity from what agent i can actually have.

Agent i has
- its own attitude R_i (body FRD -> world NED), from its autopilot;
- its own measurements, in its body frame, of every j it measures: bearings b_ij (camera) and
  ranges r_ij (range sensor), on bearing edges (i, j) in E_B and distance edges (i, j) in E_D;
- what each in-neighbour j shares on the bus (j's `share` message) about the edge (j, i):
  j's bearing b_ji in the body frame of j, j's range r_ji, and j's attitude R_j (from which i
  forms the relative attitude R_i^T R_j);
- the targets b*, d* of its edges, known from the scenario every agent loads.
Positions are never needed.

The laws (see controllers/laws.py and docs/theory.md), in the body frame of i:
    w_i = -k_b sum_{(i,j) in E_B} b_ij x b*_ij
    v_i =  k_b [ sum_{(i,j) in E_B} s_ij P(b_ij) b*_ij - sum_{(j,i) in E_B} s_ji (R_i^T R_j) P(b_ji) b*_ji ]
         - k_d [ sum_{(i,j) in E_D} c_ij r_ij b_ij   - sum_{(j,i) in E_D} c_ji (R_i^T R_j) r_ji b_ji ]
with s the law's edge scale (controllers/law_registry.py: 1/r for `gradient`, 1 for
`bearing_only`), the head sum only for laws with head terms, c = r^2/2 - d*^2/2, and
R_i^T (p_i - p_j) = r_ij b_ij on an edge measured by i, R_i^T (p_i - p_j) = -R_i^T R_j r_ji b_ji on
an edge measured by j. `paper_literal` is the seed's printed Eq. (4)/(20) (tail edges only, see
`controllers.laws.paper_literal`). The terms are controllers/law_terms.py's, the stacked kernels'
own, summed over i's edges: each result equals row i of the stacked law to round-off.

All inputs are flat arrays over agent i's own edges, so they map 1:1 onto bus messages; the
computation is vectorized over those edges (no Python loop), and `agent_velocity` does no
validation (it runs at the control rate): build inputs with `AgentInputs.checked(...)` when they
come from outside, or trust the producer on the hot path. An edge whose measurement is missing
this cycle (dropout, stale share) is simply left out of the arrays.

R^3 x S^1 (multirotors): the same inputs in the yaw-aligned level frame (`level_inputs` converts
full-attitude inputs), and `agent_velocity_r3s1` returns (v_level, yaw_rate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from . import law_terms as T
from . import so3
from .law_registry import LAW_SPECS
from .so3_rows import rotate, rotate_t  # noqa: F401  (agent_law.rotate is what callers import)

__all__ = [
    "AgentInputs",
    "AGENT_LAWS",
    "agent_velocity",
    "agent_velocity_small",
    "agent_velocity_edges",
    "rotate",
    "rotate_t",
    "yaw_rows",
    "level_edges",
    "agent_velocity_r3s1",
    "agent_inputs_from_state",
    "level_inputs",
]

AGENT_LAWS = LAW_SPECS  # every registered law has its per-agent form here

_EMPTY_IDS = np.zeros(0, dtype=np.intp)
_EMPTY_1 = np.zeros(0)
_EMPTY_3 = np.zeros((0, 3))
_EMPTY_33 = np.zeros((0, 3, 3))
for _a in (_EMPTY_IDS, _EMPTY_1, _EMPTY_3, _EMPTY_33):
    _a.flags.writeable = False  # shared defaults: never mutated


def _ids():
    return _EMPTY_IDS


def _e1():
    return _EMPTY_1


def _e3():
    return _EMPTY_3


def _e33():
    return _EMPTY_33


@dataclass(slots=True)
class AgentInputs:
    """Everything agent i uses in one control step (frames and shapes per field).

    i: agent id. R_i (3, 3): own attitude, body FRD -> world NED.
    Out bearing edges (i, j) in E_B, a of them (own measurements):
      out_ids (a,) j; b_out (a, 3) unit b_ij [body of i]; r_out (a,) range r_ij [m] (NaN if no
      range: only `bearing_only` tolerates that); bstar_out (a, 3) target b*_ij [body of i].
    Out distance edges (i, j) in E_D, c of them (own measurements):
      dist_out_ids (c,); b_dist_out (c, 3) unit bearing to j [body of i]; r_dist_out (c,) [m];
      dstar_out (c,) target distance d*_ij [m].
    In bearing edges (j, i) in E_B, h of them (from j's share):
      in_ids (h,) j; b_in (h, 3) unit b_ji [body of j]; r_in (h,) r_ji [m] (NaN allowed for
      `bearing_only`); bstar_in (h, 3) b*_ji [body of j]; R_in (h, 3, 3) R_j body -> NED.
    In distance edges (j, i) in E_D, g of them (from j's share):
      dist_in_ids (g,); b_dist_in (g, 3) [body of j]; r_dist_in (g,) [m]; dstar_in (g,) [m];
      R_dist_in (g, 3, 3) R_j.
    """

    i: int
    R_i: np.ndarray
    out_ids: np.ndarray = field(default_factory=_ids)
    b_out: np.ndarray = field(default_factory=_e3)
    r_out: np.ndarray = field(default_factory=_e1)
    bstar_out: np.ndarray = field(default_factory=_e3)
    dist_out_ids: np.ndarray = field(default_factory=_ids)
    b_dist_out: np.ndarray = field(default_factory=_e3)
    r_dist_out: np.ndarray = field(default_factory=_e1)
    dstar_out: np.ndarray = field(default_factory=_e1)
    in_ids: np.ndarray = field(default_factory=_ids)
    b_in: np.ndarray = field(default_factory=_e3)
    r_in: np.ndarray = field(default_factory=_e1)
    bstar_in: np.ndarray = field(default_factory=_e3)
    R_in: np.ndarray = field(default_factory=_e33)
    dist_in_ids: np.ndarray = field(default_factory=_ids)
    b_dist_in: np.ndarray = field(default_factory=_e3)
    r_dist_in: np.ndarray = field(default_factory=_e1)
    dstar_in: np.ndarray = field(default_factory=_e1)
    R_dist_in: np.ndarray = field(default_factory=_e33)

    @classmethod
    def checked(cls, i: int, R_i, **arrays) -> "AgentInputs":
        """Validated constructor: converts to float/int arrays, checks shapes and finiteness.

        Raises ValueError naming the field. Ranges may be NaN (no range sensor on that edge);
        everything else must be finite; R matrices must be rotations to 1e-6.
        """
        unknown = set(arrays) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"AgentInputs: unknown field(s) {sorted(unknown)}")
        out: dict[str, np.ndarray] = {}
        R_i = np.asarray(R_i, dtype=float)
        _check_rot("R_i", R_i.reshape(1, 3, 3) if R_i.shape == (3, 3) else R_i, single=True)
        groups = {
            "out": ("out_ids", "b_out", "r_out", "bstar_out"),
            "dist_out": ("dist_out_ids", "b_dist_out", "r_dist_out", "dstar_out"),
            "in": ("in_ids", "b_in", "r_in", "bstar_in", "R_in"),
            "dist_in": ("dist_in_ids", "b_dist_in", "r_dist_in", "dstar_in", "R_dist_in"),
        }
        for group, names in groups.items():
            ids = np.asarray(arrays.get(names[0], _EMPTY_IDS))
            if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
                raise ValueError(f"AgentInputs.{names[0]}: expected a 1-D integer array, got shape {ids.shape} dtype {ids.dtype}")
            k = ids.shape[0]
            out[names[0]] = ids.astype(np.intp)
            for name in names[1:]:
                if name not in arrays and k:
                    raise ValueError(f"AgentInputs.{name}: missing ({group} has {k} edges)")
                want = (k, 3, 3) if name.startswith("R_") else (k, 3) if name.startswith("b") else (k,)
                a = np.asarray(arrays[name], dtype=float) if name in arrays else np.zeros(want)
                if a.shape != want:
                    raise ValueError(f"AgentInputs.{name}: expected shape {want}, got {a.shape}")
                if name.startswith("r_"):
                    if np.any(a[~np.isnan(a)] <= 0) or np.any(np.isinf(a)):
                        raise ValueError(f"AgentInputs.{name}: ranges must be > 0 and finite (or NaN)")
                elif not np.all(np.isfinite(a)):
                    raise ValueError(f"AgentInputs.{name}: non-finite value")
                if name.startswith("b") and k and np.max(np.abs(np.linalg.norm(a, axis=1) - 1.0)) > 1e-6:
                    raise ValueError(f"AgentInputs.{name}: bearings must be unit vectors")
                if name.startswith("R_") and k:
                    _check_rot(name, a)
                out[name] = a
        return cls(int(i), R_i, **out)


def _check_rot(name: str, R: np.ndarray, single: bool = False) -> None:
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"AgentInputs.{name}: expected shape (3, 3){'' if single else ' per edge'}, got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"AgentInputs.{name}: non-finite value")
    err = np.abs(np.einsum("kji,kjl->kil", R, R) - np.eye(3)).max()
    if err > 1e-6 or np.any(np.linalg.det(R) < 0):
        raise ValueError(f"AgentInputs.{name}: not a rotation matrix (|R^T R - I| = {err:.2g})")


def agent_velocity(inputs: AgentInputs, law: str = "gradient", k_bearing: float = 1.0,
                   k_distance: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Agent i's body-frame command (v_body (3,), w_body (3,)) for `law` (see module docstring).

    The law's terms (controllers/law_terms.py) summed over agent i's own edges. No validation
    (hot path): `inputs` must have consistent shapes (see AgentInputs.checked).
    """
    x = inputs
    spec = LAW_SPECS.get(law)
    if spec is None:
        raise ValueError(f"unknown law {law!r}; expected one of {tuple(LAW_SPECS)}")
    k_pos, k_rot, k_dist = T.gains(spec, k_bearing, k_distance)
    R_i = x.R_i
    dist = len(x.b_dist_out) or len(x.b_dist_in)
    if spec.seed_printed:
        # the seed's Eq. (4) / (20) as printed: bearing terms from the world pbar_ij = R_i b_ij
        # and the body b*_ij, rotated by R_i^T once summed; its distance terms stay world vectors
        v_world, w_world = _tail_sums(spec, x.b_out @ R_i.T, x, k_pos, k_rot)
        v_body, w_body = R_i.T @ v_world, R_i.T @ w_world
        if dist:
            f_out, f_in_world = _distance_sums(x, k_dist)
            v_body += R_i @ f_out + f_in_world
        return v_body, w_body
    v_body, w_body = _tail_sums(spec, x.b_out, x, k_pos, k_rot)
    v_world = None  # head terms, world frame
    if spec.head_terms and len(x.b_in):
        # -sum_j R_j g_ji, g_ji in the body of j
        g = T.project(x.b_in, x.bstar_in, _edge_scale(spec, x.r_in))
        v_world = -k_pos * np.einsum("hab,hb->a", x.R_in, g)
    if dist:
        f_out, f_in_world = _distance_sums(x, k_dist)
        v_body = v_body + f_out
        v_world = f_in_world if v_world is None else v_world + f_in_world
    if v_world is not None:
        v_body = v_body + R_i.T @ v_world
    return v_body, w_body


def _edge_scale(spec, r: np.ndarray) -> np.ndarray | None:
    """s per bearing edge from ranges r (None for s = 1: the ranges are not read)."""
    return spec.edge_scale(1.0 / r) if spec.needs_range else None


def _tail_sums(spec, b: np.ndarray, x: AgentInputs, k_pos: float, k_rot: float) -> tuple[np.ndarray, np.ndarray]:
    """(sum_j g_ij, sum_j h_ij) over i's out bearing edges, from b (a, 3) (b_ij, or the seed's
    pbar_ij) and b*_ij, in the frame of b; k_pos, k_rot from `law_terms.gains`. -> ((3,), (3,))."""
    if not len(b):
        return np.zeros(3), np.zeros(3)
    bs = x.bstar_out
    g = T.project(b, bs)
    s = _edge_scale(spec, x.r_out)
    v = (np.add.reduce(g, axis=0) if s is None else s @ g) * k_pos
    # b^T b* = sum_j b_ij b*_ij^T: the rotation terms summed before their contraction
    w = T.cross_of_outer((b.T @ bs).ravel()) * k_rot
    return v, w


def _distance_sums(x: AgentInputs, k_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """(sum_{(i,j) in E_D} f_ij [body of i], -sum_{(j,i) in E_D} R_j f_ji [world]) with
    u_ij = r_ij b_ij (body of i) and u_ji = r_ji b_ji (body of j). -> ((3,), (3,))."""
    f_out, f_in = np.zeros(3), np.zeros(3)
    if len(x.b_dist_out):
        r = x.r_dist_out
        f_out = (T.distance_factor(r * r, x.dstar_out, k_dist) * r) @ x.b_dist_out
    if len(x.b_dist_in):
        r = x.r_dist_in
        c_r = T.distance_factor(r * r, x.dstar_in, k_dist) * r
        f_in = -np.einsum("gab,gb->a", x.R_dist_in, c_r[:, None] * x.b_dist_in)
    return f_out, f_in


def agent_velocity_small(inputs: AgentInputs, law: str = "gradient", k_bearing: float = 1.0,
                         k_distance: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """`agent_velocity` in plain floats (`agent_velocity_edges` on the rows of `inputs`). Equal
    to `agent_velocity` to round-off. -> (v_body (3,), w_body (3,))."""
    x = inputs
    out = list(zip(x.b_out.tolist(), x.r_out.tolist(), x.bstar_out.tolist()))
    dout = list(zip(x.b_dist_out.tolist(), x.r_dist_out.tolist(), x.dstar_out.tolist()))
    inn = list(zip(x.R_in.tolist(), x.b_in.tolist(), x.r_in.tolist(), x.bstar_in.tolist()))
    din = list(zip(x.R_dist_in.tolist(), x.b_dist_in.tolist(), x.r_dist_in.tolist(), x.dstar_in.tolist()))
    v, w = agent_velocity_edges(law, k_bearing, k_distance, x.R_i.tolist(), out, dout, inn, din)
    return np.array(v), np.array(w)


def agent_velocity_edges(law: str, k_bearing: float, k_distance: float, R_i: list, out, dout, inn,
                         din) -> tuple[list, list]:
    """Agent i's body-frame command for `law` from its edges in Python floats, edge by edge: the
    same terms as `agent_velocity` (law_terms.project3 / cross3 / distance_factor), summed in the
    same grouping. An agent has a handful of edges, where numpy's per-call cost is most of the
    time. Equal to `agent_velocity` to round-off.

    R_i: R_i as nested lists (3 x 3); out: (b_ij, r_ij, b*_ij) per out bearing edge; dout:
    (b_ij, r_ij, d*_ij) per out distance edge; inn: (R_j rows, b_ji, r_ji, b*_ji) per in bearing
    edge; din: (R_j rows, b_ji, r_ji, d*_ji) per in distance edge; vectors 3-sequences in the
    frames of AgentInputs. -> (v_body, w_body) as 3-lists.
    """
    spec = LAW_SPECS.get(law)
    if spec is None:
        raise ValueError(f"unknown law {law!r}; expected one of {tuple(LAW_SPECS)}")
    k_pos, k_rot, k_dist = T.gains(spec, k_bearing, k_distance)
    if spec.seed_printed:
        # the seed's Eq. (4) / (20) as printed: bearing terms from the world pbar_ij = R_i b_ij
        # and the body b*_ij, rotated by R_i^T once summed; its distance terms stay world vectors
        v_world, w_world = _tail_sums_edges(spec, [(rotate(R_i, b), r, bs) for b, r, bs in out], k_pos, k_rot)
        v_body, w_body = rotate_t(R_i, v_world), rotate_t(R_i, w_world)
        if dout or din:
            f_out, f_in_world = _distance_sums_edges(dout, din, k_dist)
            f = rotate(R_i, f_out)
            v_body = [v_body[c] + (f[c] + f_in_world[c]) for c in range(3)]
        return v_body, w_body
    v_body, w_body = _tail_sums_edges(spec, out, k_pos, k_rot)
    v_world = None  # head terms, world frame
    if spec.head_terms and inn:
        # -sum_j R_j g_ji, g_ji in the body of j
        a0 = a1 = a2 = 0.0
        for R_j, b, r, bs in inn:
            g0, g1, g2 = T.project3(b, bs)
            if spec.needs_range:
                s = spec.edge_scale(1.0 / r if r else math.inf)
                g0, g1, g2 = g0 * s, g1 * s, g2 * s
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_j
            a0 += r00 * g0 + r01 * g1 + r02 * g2
            a1 += r10 * g0 + r11 * g1 + r12 * g2
            a2 += r20 * g0 + r21 * g1 + r22 * g2
        v_world = [-k_pos * a0, -k_pos * a1, -k_pos * a2]
    if dout or din:
        f_out, f_in_world = _distance_sums_edges(dout, din, k_dist)
        v_body = [v_body[c] + f_out[c] for c in range(3)]
        v_world = f_in_world if v_world is None else [v_world[c] + f_in_world[c] for c in range(3)]
    if v_world is not None:
        u = rotate_t(R_i, v_world)
        v_body = [v_body[0] + u[0], v_body[1] + u[1], v_body[2] + u[2]]
    return v_body, w_body


def _tail_sums_edges(spec, out, k_pos: float, k_rot: float) -> tuple[list, list]:
    """`_tail_sums` edge by edge: out (b, r, b*) with b in the frame of b*. -> (3-list, 3-list)."""
    v0 = v1 = v2 = w0 = w1 = w2 = 0.0
    for b, r, bs in out:
        g0, g1, g2 = T.project3(b, bs)
        if spec.needs_range:
            s = spec.edge_scale(1.0 / r if r else math.inf)
            g0, g1, g2 = g0 * s, g1 * s, g2 * s
        v0, v1, v2 = v0 + g0, v1 + g1, v2 + g2
        h0, h1, h2 = T.cross3(b, bs)
        w0, w1, w2 = w0 + h0, w1 + h1, w2 + h2
    return [v0 * k_pos, v1 * k_pos, v2 * k_pos], [w0 * k_rot, w1 * k_rot, w2 * k_rot]


def _distance_sums_edges(dout, din, k_dist: float) -> tuple[list, list]:
    """`_distance_sums` edge by edge. -> (3-list [body of i], 3-list [world])."""
    f0 = f1 = f2 = 0.0
    for b, r, ds in dout:
        c = T.distance_factor(r * r, ds, k_dist) * r
        f0, f1, f2 = f0 + c * b[0], f1 + c * b[1], f2 + c * b[2]
    a0 = a1 = a2 = 0.0
    for R_j, b, r, ds in din:
        c = T.distance_factor(r * r, ds, k_dist) * r
        u0, u1, u2 = c * b[0], c * b[1], c * b[2]
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_j
        a0 += r00 * u0 + r01 * u1 + r02 * u2
        a1 += r10 * u0 + r11 * u1 + r12 * u2
        a2 += r20 * u0 + r21 * u1 + r22 * u2
    return [f0, f1, f2], [-a0, -a1, -a2]


def agent_velocity_r3s1(inputs: AgentInputs, law: str = "gradient", k_bearing: float = 1.0,
                        k_distance: float = 1.0, small: bool = False) -> tuple[np.ndarray, float]:
    """R^3 x S^1 reduction: (v_level (3,) [level frame of i], yaw_rate [rad/s, about NED down]).

    `inputs` must be level-frame inputs: R_i, R_in, R_dist_in yaw-only (Rz(psi)), bearings and
    targets in the yaw-aligned level frames (see `level_inputs`; targets from
    `controllers.laws.level_bearing_targets`). The yaw rate is the e3 component of the SE(3)
    rotation term at yaw-only attitudes, d phi / d psi_i = e3 . grad_eps_i phi. small: evaluated
    by `agent_velocity_small`.
    """
    v_level, w_level = (agent_velocity_small if small else agent_velocity)(inputs, law, k_bearing, k_distance)
    return v_level, float(w_level[2])


def _yaw_only(R: np.ndarray) -> np.ndarray:
    """Rz(psi) with psi the yaw (ZYX) of R: (..., 3, 3) -> (..., 3, 3)."""
    return so3.yaw_matrix(so3.yaw_of(R))


def level_inputs(inputs: AgentInputs, bstar_out_level: np.ndarray | None = None,
                 bstar_in_level: np.ndarray | None = None) -> AgentInputs:
    """De-rotate full-attitude body-frame inputs into yaw-aligned level frames (multirotor mode).

    b_level = Rz(psi)^T R b_body for each measurer's own attitude R; attitudes become Rz(psi).
    Targets: pass level-frame targets (from `level_bearing_targets`); by default the body-frame
    targets are kept (right when the target attitudes are yaw-only).
    """
    x = inputs

    def lev(R, b):  # (k,3,3), (k,3) -> Rz^T R b
        Rz = _yaw_only(R)
        return np.einsum("kba,kb->ka", Rz, np.einsum("kab,kb->ka", R, b)), Rz

    Ri = x.R_i[None]
    Rz_i = _yaw_only(Ri)
    M_i = Rz_i[0].T @ x.R_i
    b_in, Rz_in = lev(x.R_in, x.b_in)
    b_din, Rz_din = lev(x.R_dist_in, x.b_dist_in)
    return AgentInputs(
        x.i, Rz_i[0],
        x.out_ids, x.b_out @ M_i.T, x.r_out, x.bstar_out if bstar_out_level is None else np.asarray(bstar_out_level, float),
        x.dist_out_ids, x.b_dist_out @ M_i.T, x.r_dist_out, x.dstar_out,
        x.in_ids, b_in, x.r_in, x.bstar_in if bstar_in_level is None else np.asarray(bstar_in_level, float), Rz_in,
        x.dist_in_ids, b_din, x.r_dist_in, x.dstar_in, Rz_din,
    )


def yaw_rows(R: list) -> list:
    """Rz(psi) as nested lists for psi = so3.yaw_of(R), R nested lists (3 x 3)."""
    psi = math.atan2(R[1][0], R[0][0])
    c, s = math.cos(psi), math.sin(psi)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def level_edges(R_i: list, out, dout, inn, din, bstar_out_level, bstar_in_level) -> tuple:
    """`level_inputs` on the edge lists of `agent_velocity_edges`: b_level = Rz(psi)^T R b for
    each measurer's own attitude R, attitudes Rz(psi); bstar_out_level / bstar_in_level: the
    level-frame targets of the kept edges, in order. -> (Rz_i, out, dout, inn, din)."""
    Rz_i = yaw_rows(R_i)

    def lev(Rz, R, b):  # Rz^T R b
        return rotate_t(Rz, rotate(R, b))

    out_l = [(lev(Rz_i, R_i, b), r, bs) for (b, r, _), bs in zip(out, bstar_out_level)]
    dout_l = [(lev(Rz_i, R_i, b), r, ds) for b, r, ds in dout]
    inn_l = []
    for (R_j, b, r, _), bs in zip(inn, bstar_in_level):
        Rz_j = yaw_rows(R_j)
        inn_l.append((Rz_j, lev(Rz_j, R_j, b), r, bs))
    din_l = []
    for R_j, b, r, ds in din:
        Rz_j = yaw_rows(R_j)
        din_l.append((Rz_j, lev(Rz_j, R_j, b), r, ds))
    return Rz_i, out_l, dout_l, inn_l, din_l


def agent_inputs_from_state(p, R, bearing_edges, bearing_targets, distance_edges=None,
                            distance_targets=None, i: int = 0) -> AgentInputs:
    """Agent i's exact inputs from the true state (reference and tests).

    p (n, 3) NED, R (n, 3, 3) body -> NED, bearing_edges (m, 2), bearing_targets (m, 3) [body of
    the tail], distance_edges (k, 2), distance_targets (k,) metres. For R^3 x S^1 pass yaw-only
    R and level-frame targets: the result is then agent i's level-frame inputs.
    """
    p = np.asarray(p, dtype=float)
    R = np.asarray(R, dtype=float)
    be = np.asarray(bearing_edges, dtype=np.intp).reshape(-1, 2)
    bt = np.asarray(bearing_targets, dtype=float).reshape(-1, 3)
    de = np.zeros((0, 2), np.intp) if distance_edges is None else np.asarray(distance_edges, np.intp).reshape(-1, 2)
    dt = np.zeros(0) if distance_targets is None else np.asarray(distance_targets, dtype=float).reshape(-1)

    def meas(e):  # b_ab = R_a^T (p_a - p_b)/r in the body of a, r
        u = p[e[:, 0]] - p[e[:, 1]]
        r = np.linalg.norm(u, axis=1)
        return np.einsum("kba,kb->ka", R[e[:, 0]], u / r[:, None]), r

    out, inn = be[:, 0] == i, be[:, 1] == i
    dout, din = de[:, 0] == i, de[:, 1] == i
    b_o, r_o = meas(be[out])
    b_i, r_i = meas(be[inn])
    b_do, r_do = meas(de[dout])
    b_di, r_di = meas(de[din])
    return AgentInputs(
        int(i), R[i].copy(),
        be[out, 1], b_o, r_o, bt[out],
        de[dout, 1], b_do, r_do, dt[dout],
        be[inn, 0], b_i, r_i, bt[inn], R[be[inn, 0]],
        de[din, 0], b_di, r_di, dt[din], R[de[din, 0]],
    )
