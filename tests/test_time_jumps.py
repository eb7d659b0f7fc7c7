"""Bounded, monotonic time in the bus consumers: TimeGate, the monitor's grid, converged_for.

A forged or corrupted timestamp far in the future must cost one counter increment, not one
grid row per 0.1 s up to it; a genuine jump of the whole swarm's clock is followed after it is
confirmed, and the gap neither emits rows nor counts as flown or converged time.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from controllers.scenario import load_scenario
from swarm_bridge.bus.timegate import ADOPTED, JUMP, OK, TimeGate
from swarm_bridge.monitor import AgentSample, MetricsRow, MonitorCore, converged_for


@pytest.fixture(scope="module")
def cube8():
    return load_scenario("cube8")


def _sample(scn, i, t, noise=0.0):
    return AgentSample(agent=i, t_sim=t, p_ned=np.asarray(scn.p_target[i], float) + noise,
                       R_ned_body=np.asarray(scn.R_target[i], float))


def _fly(core, scn, t0, t1, dt=0.1):
    rows = []
    for k in range(int(round((t1 - t0) / dt))):
        for i in range(scn.n):
            rows += core.on_state(_sample(scn, i, t0 + k * dt))
    return rows


def test_gate_drops_a_single_jump_and_adopts_a_confirmed_one():
    g = TimeGate(5.0, confirm=3, sources=True)
    assert g.check(0.0, "a") == OK and g.check(1.0, "b") == OK
    assert g.check(1e5, "a") == JUMP and g.t_ref == 1.0  # one source: dropped, the reference stays
    assert g.check(1e5 + 0.1, "a") == JUMP  # the same source again does not confirm
    assert g.check(1e5 + 0.2, "b") == JUMP
    assert g.check(1e5 + 0.3, "c") == ADOPTED and g.t_ref == pytest.approx(1e5 + 0.3)
    assert g.last_jump == (pytest.approx(1.0), pytest.approx(1e5 + 0.3))
    assert g.check(0.5, "a") == OK and g.t_ref == pytest.approx(1e5 + 0.3)  # never goes back
    assert g.check(math.nan, "a") == JUMP and g.check(math.inf, "a") == JUMP


def test_gate_old_timeline_votes_down_a_stale_candidate():
    g = TimeGate(5.0, confirm=3, sources=False)
    g.check(10.0)
    assert g.check(1e6) == JUMP
    for k in range(5):  # the real clock goes on: the forged candidate loses its vote
        assert g.check(10.1 + 0.1 * k) == OK
    assert g.check(1e6 + 0.1) == JUMP and g.check(1e6 + 0.2) == JUMP  # two more do not reach 3
    assert g.t_ref < 20


def test_monitor_one_future_state_is_one_counter_not_a_million_rows(cube8):
    core = MonitorCore(cube8, grid_dt=0.1)
    _fly(core, cube8, 0.0, 5.0)
    n_rows = len(core.rows)
    t0 = time.perf_counter()
    rows = core.on_state(_sample(cube8, 3, 1e5))
    assert time.perf_counter() - t0 < 0.5  # no loop over the 1e6 grid times up to it
    assert rows == [] and core.time_jumps == 1
    rows = _fly(core, cube8, 5.0, 10.0)
    # the grid goes on from where it was, at one row per 0.1 s (the last one waits for its states)
    assert len(core.rows) - n_rows == pytest.approx(50, abs=2)
    assert max(r.t_sim for r in core.rows) < 10.0 + 1e-6
    assert core.skipped_s == 0.0


def test_monitor_whole_swarm_jump_skips_the_gap(cube8):
    core = MonitorCore(cube8, grid_dt=0.1)
    _fly(core, cube8, 0.0, 5.0)
    n_rows = len(core.rows)
    _fly(core, cube8, 1000.0, 1005.0)  # the SITL's clock jumped by ~995 s for everyone
    new = core.rows[n_rows:]
    assert len(core.jumps) == 1 and core.skipped_s == pytest.approx(995.0, abs=0.5)
    assert len(new) < 60  # ~5 s of rows after the jump, not 10 000 for the gap
    assert all(r.t_sim >= 1000.0 - 1e-9 for r in new[1:])
    flown = core.rows[-1].t_sim - core.rows[0].t_sim - core.skipped_s
    assert flown == pytest.approx(10.0, abs=0.5)  # the gap does not count as flown time


def test_converged_streak_breaks_at_a_skipped_gap(cube8):
    def row(t, err):
        return MetricsRow(t_sim=t, bearing_error=err, distance_error=0.0, cost=0.0, shape_error=0.0, scale=1.0,
                          centroid=np.zeros(3), n_reporting=8, worst_agent=0)

    rows = [row(0.1 * k, 1e-5) for k in range(20)] + [row(1000.0 + 0.1 * k, 1e-5) for k in range(10)]
    assert converged_for(rows, 1e-3, 8) == pytest.approx(1000.9, abs=1e-6)  # without a gap limit
    assert converged_for(rows, 1e-3, 8, max_gap_s=0.15) == pytest.approx(0.9, abs=1e-6)
