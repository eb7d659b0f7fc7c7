"""A neighbour's Share digested once per process (ShareDigest) gives every agent the entry
AgentCore.share_entry cuts from the decoded Share, bit for bit, and nothing to the others."""

from __future__ import annotations

import numpy as np
import pytest

from controllers import so3
from controllers.scenario import load_scenario
from swarm_bridge.agent.core import AgentCore
from swarm_bridge.agent.inbox import ShareDigest
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import Camera, Range, Share, ShareColumns


def _shares(sc, seed: int):
    """Every agent's Share from a random pose of the swarm: {j: payload}."""
    rng = np.random.default_rng(seed)
    n = sc.n
    p = rng.normal(scale=5.0, size=(n, 3))
    R = [so3.exp(rng.normal(scale=0.5, size=3)) for _ in range(n)]
    out = {}
    for j in range(n):
        ids = np.array([k for k in range(n) if k != j])
        u = p[j] - p[ids]
        r = np.linalg.norm(u, axis=1)
        b = (u / r[:, None]) @ R[j]
        q = so3.matrix_to_quat_wxyz(R[j])
        q = q / np.linalg.norm(q)
        cam = Camera(j, 1, 1.0, 0.0, ids, b, np.zeros(n - 1), q)
        rg = Range(j, 1, 1.0, 0.0, ids, r, np.zeros(n - 1))
        msg = AgentCore(sc, j).share_message(3, 1.0, q, cam, rg)
        out[j] = msg.encode()
    return out


@pytest.mark.parametrize("name", ["cube8", "mixed-3b3d"])
@pytest.mark.parametrize("seed", [0, 1])
def test_every_agent_gets_the_entry_share_entry_gives(name, seed):
    sc = load_scenario(name)
    cores = [AgentCore(sc, i) for i in range(sc.n)]
    for j, payload in _shares(sc, seed).items():
        d = ShareDigest.of(ShareColumns.decode(payload, sc.n), keys.share("run", j))
        full = Share.decode(payload, sc.n)
        for i, core in enumerate(cores):
            want, got = core.share_entry(full), d.entry(i)
            if want is None:
                assert got is None and i not in full.ids.tolist()
                continue
            assert (got.j, got.t_meas, got.r, got.flags) == (want.j, want.t_meas, want.r, want.flags) or (
                np.isnan(want.r) and np.isnan(got.r) and (got.j, got.flags) == (want.j, want.flags))
            assert [list(r) for r in got.R_rows] == want.R_rows and list(got.b_list) == want.b_list
            assert np.array_equal(got.R_j, want.R_j) and np.array_equal(got.b, want.b)
            with pytest.raises(ValueError):
                got.R_j[0, 0] = 0.0  # one R_j for every hosted agent: nobody writes to it
            with pytest.raises(ValueError):
                got.b[0] = 0.0


def test_a_share_on_another_agents_key_is_dropped():
    sc = load_scenario("cube8")
    payload = _shares(sc, 0)[2]
    assert ShareDigest.of(ShareColumns.decode(payload, sc.n), keys.share("run", 3)) is None
    assert ShareDigest.of(ShareColumns.decode(payload, sc.n), keys.share("run", 2)) is not None
