"""The SITL's `--max-catchup` (used by the rehearsal): after a stall the sim clock slips instead of
running the missed ticks back to back, so sim time never jumps ahead of the agents' setpoints."""

from __future__ import annotations

import time

import numpy as np

from sitl.server import Sitl
from swarm_bridge.procs import free_udp_block


def _run_with_stall(max_catchup: float | None, stall_s: float = 0.4, duration: float = 0.8):
    sitl = Sitl.create(np.zeros((2, 3)) + [[0, 0, -10], [2, 0, -10]], np.broadcast_to(np.eye(3), (2, 3, 3)).copy(),
                       base_port=free_udp_block(2), speedup=1.0)
    if max_catchup is not None:
        sitl.max_catchup_s = max_catchup
    stalled = []
    gaps = []  # sim-time advance between consecutive wall samples around the stall
    last = [None]

    def hook(t, p, R):
        now = time.monotonic()
        if last[0] is not None:
            gaps.append((now - last[0][0], t - last[0][1]))
        last[0] = (now, t)
        if t >= 0.2 and not stalled:
            stalled.append(t)
            time.sleep(stall_s)  # the host stalls the SITL process

    sitl.world.tick_hooks.append(hook)
    try:
        st = sitl.run(duration=duration)
    finally:
        sitl.close()
    return st, gaps


def test_slip_instead_of_burst_after_a_stall():
    st, gaps = _run_with_stall(0.1)
    assert st.slipped_s > 0.25  # the stall was not caught up ...
    assert st.wall_s > st.sim_s + 0.25  # ... so the run took longer in wall time
    # after the stall no burst: at most ~max_catchup of sim time runs back to back
    fast_sim = sum(dsim for dwall, dsim in gaps if dwall < 1e-3)
    assert fast_sim < 0.1 + 0.05, fast_sim


def test_default_still_catches_up():
    st, gaps = _run_with_stall(None)
    assert st.slipped_s == 0.0
    assert st.wall_s < st.sim_s + 0.15  # caught up: real time without drift
    fast_sim = sum(dsim for dwall, dsim in gaps if dwall < 1e-3)
    assert fast_sim > 0.25  # the missed ticks ran back to back
