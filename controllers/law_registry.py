"""The formation laws by name: what each law is, written once for every part that runs one.

The stacked kernels (`controllers.laws`), the per-agent law (`controllers.agent_law`), the
simulator, the scenario checks, the rehearsal and the CLIs all look a law up here; none of them
names a law itself. A law is a `LawSpec`:

    name            the key in scenarios ([control] law) and on the command line (--law)
    range_exponent  the bearing edge scale s_ij = r_ij^-range_exponent on the position terms:
                    1 for the exact gradient (d b_ij / d p_i = R_i^T P(pbar_ij) / r_ij), 0 for the
                    bearing-only law (no range needed); any other value scales each edge's
                    term by a positive factor, so it stays a descent direction
    head_terms      the bearing head-edge terms -s_ji (R_i^T R_j) P(b_ji) b*_ji (they need the
                    neighbour's share: b_ji, r_ji, R_j); distance terms always act on both ends
    seed_printed    the seed's Eq. (4) / Eq. (20) as printed (sign flipped, frames mixed, tail
                    edges only): kept to document its errors, never a descent direction

    v_i = k_b [ sum_{(i,j) in E_B} s_ij P(b_ij) b*_ij - [head_terms] sum_{(j,i) in E_B} s_ji (R_i^T R_j) P(b_ji) b*_ji ]
          - k_d R_i^T sum_{edges touching i} (r^2/2 - d*^2/2) (p_i - p_other)
    w_i = -k_b sum_{(i,j) in E_B} b_ij x b*_ij

Adding a law is one `register(LawSpec(...))` call plus its tests (tests/test_law_registry.py
registers one that exists only there and runs it through the simulator and the per-agent law).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LawSpec", "register", "unregister", "spec", "names", "LAW_SPECS"]


@dataclass(frozen=True)
class LawSpec:
    """One formation law (see the module docstring for the equation each field selects)."""

    name: str
    range_exponent: int = 1
    head_terms: bool = True
    seed_printed: bool = False
    summary: str = ""

    @property
    def needs_range(self) -> bool:
        """Whether the law reads ranges on bearing edges (r_ij, and r_ji from the share)."""
        return self.range_exponent != 0

    def edge_scale(self, inv_r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray | None:
        """s = (1/r)^range_exponent per bearing edge from inv_r (m,) = 1 / r_ij, or None when s = 1
        (no range read). For range_exponent 1 this is inv_r itself (the kernels scale in place)."""
        e = self.range_exponent
        if e == 0:
            return None
        if e == 1:
            return inv_r
        return np.power(inv_r, float(e), out=out)


LAW_SPECS: dict[str, LawSpec] = {}


def register(law: LawSpec) -> LawSpec:
    """Add a law; ValueError if its name is taken or its fields contradict each other."""
    if not law.name.isidentifier():
        raise ValueError(f"law name {law.name!r}: must be an identifier")
    if law.name in LAW_SPECS:
        raise ValueError(f"law {law.name!r} is already registered")
    if law.seed_printed and (law.head_terms or law.range_exponent != 1):
        raise ValueError(f"law {law.name!r}: the seed's printed law has no head terms and scales by 1/r")
    LAW_SPECS[law.name] = law
    return law


def unregister(name: str) -> None:
    """Remove a law (tests that register their own)."""
    LAW_SPECS.pop(name, None)


def names() -> tuple[str, ...]:
    """The registered law names, in registration order."""
    return tuple(LAW_SPECS)


def spec(name: str) -> LawSpec:
    """The law called `name`; ValueError listing the choices otherwise."""
    try:
        return LAW_SPECS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown law {name!r} (one of: {', '.join(LAW_SPECS)})") from None


register(LawSpec("gradient", range_exponent=1,
                 summary="exact negative gradient of the cost: tail and head terms, 1/r"))
register(LawSpec("bearing_only", range_exponent=0,
                 summary="the gradient without 1/r (Zhao-Zelazo style): needs no range"))
register(LawSpec("paper_literal", range_exponent=1, head_terms=False, seed_printed=True,
                 summary="the seed's Eq. (4) and Eq. (20) as printed (diverges)"))
