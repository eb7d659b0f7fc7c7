"""Waiting in tests: for a condition (polled), and for fresh States of a running rehearsal
(Rehearsal or FlightRehearsal)."""

from __future__ import annotations

import time


def wait_for(pred, timeout: float = 5.0, step: float = 0.02):
    """Poll pred() every `step` s until it returns something other than None or False, for at
    most `timeout` s; -> that value, else pred()'s value at the deadline."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v is not None and v is not False:
            return v
        time.sleep(step)
    return pred()


def states_after(rh, i: int, t_wall: float, k: int = 3, timeout: float = 10.0, watch=("sitl",)):
    """Wait until agent i has published k States stamped after wall time t_wall; return the
    latest. watch: the children whose death fails the wait (Rehearsal.wait_until)."""
    got = []

    def pred():
        st = rh.last_state.get(i)
        if st is not None and st.t_wall > t_wall and (not got or st.seq != got[-1].seq):
            got.append(st)
        return len(got) >= k

    assert rh.wait_until(pred, timeout, watch=watch), f"agent {i}: no fresh State"
    return got[-1]
