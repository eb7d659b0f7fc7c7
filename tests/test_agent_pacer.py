"""The agent's pacing, with time injected: SimClock extrapolation and the control-slot grid."""

from __future__ import annotations

import math

import pytest

from swarm_bridge.agent.pacer import Pacer, SimClock
from swarm_bridge.bus.timegate import JUMP, OK


def test_sim_clock_extrapolates_at_its_speedup_for_at_most_1_5_periods_and_never_goes_back():
    c = SimClock()
    assert c.now(mono=7.0) == 7.0  # no Clock yet (the field): the monotonic clock
    c.adopt(10.0, speedup=2.0, t_wall_pub=0.0, mono=100.0, wall=0.0)
    c.adopt(10.1, speedup=2.0, t_wall_pub=0.0, mono=100.05, wall=0.0)
    assert c.period == pytest.approx(0.1)
    assert c.now(mono=100.075) == pytest.approx(10.15)  # 0.025 wall s x 2
    assert c.now(mono=101.0) == pytest.approx(10.1 + 1.5 * 0.1)  # capped: the SITL may have stalled
    assert c.now(mono=100.06) == pytest.approx(10.25)  # never back, even if asked earlier
    assert c.now(mono=101.0, t_camera=11.0) == 11.0  # never behind the newest camera stamp


def test_sim_clock_backdates_a_queued_clock_by_its_publish_stamp_at_most_0_1_s():
    c = SimClock()
    c.adopt(1.0, speedup=1.0, t_wall_pub=999.97, mono=50.0, wall=1000.0)
    assert c.t_clock_mono == pytest.approx(49.97)
    c.adopt(1.1, speedup=1.0, t_wall_pub=990.0, mono=51.0, wall=1000.0)
    assert c.t_clock_mono == pytest.approx(50.9)
    assert c.quiet_s(52.0) == pytest.approx(1.1)


def test_sim_clock_gate_drops_a_jump_ahead_of_the_extrapolation():
    c = SimClock()
    c.adopt(10.0, speedup=1.0, t_wall_pub=0.0, mono=0.0, wall=0.0)
    assert c.check(10.5, mono=0.5) == OK
    assert c.check(10.0 + c.JUMP_S + 1.0, mono=0.5) == JUMP


def test_pacer_slots_camera_ticks_and_owed_fills():
    p = Pacer(0.02)
    p.anchor(1.0)
    p.anchor(5.0)  # only the first camera sets the grid
    assert p.slot(1.0) == 0 and p.slot(1.0099) == 0 and p.slot(1.0101) == 1
    p.take(0)
    # a fresh camera in slot 3 with slots 1, 2 unticked: it ticks now and owes slot 2 a fill
    assert p.due(3, camera_ready=True, clock_seen=True, clock_quiet_s=0.0, mono=0.0) == ("camera", 3)
    p.take(3)
    assert p.wait_s(t_sim=1.06, speedup=1.0, clock_seen=True, clock_quiet_s=0.0, mono=0.0) == 0.0
    assert p.due(3, camera_ready=False, clock_seen=True, clock_quiet_s=0.0, mono=0.0) == ("fill", 3)
    assert p.due(3, camera_ready=False, clock_seen=True, clock_quiet_s=0.0, mono=0.0) == ("", 3)
    # no camera: the slot is filled by a clock tick once the next one begins
    assert p.due(5, camera_ready=False, clock_seen=True, clock_quiet_s=0.0, mono=0.0) == ("clock", 4)
    assert p.due(5, camera_ready=False, clock_seen=False, clock_quiet_s=math.inf, mono=0.0) == ("wall", 4)


def test_pacer_waits_for_the_next_slot_boundary_in_sim_time_and_holds_on_a_stalled_clock():
    p = Pacer(0.02)
    p.anchor(0.0)
    p.take(10)  # slot 10 spans [0.19, 0.21): the next boundary is 0.23 in sim time
    assert p.wait_s(t_sim=0.20, speedup=2.0, clock_seen=True, clock_quiet_s=0.0, mono=0.0) == pytest.approx(0.015)
    assert p.wait_s(t_sim=0.0, speedup=0.1, clock_seen=True, clock_quiet_s=0.0, mono=0.0) == 0.25  # at most
    assert p.tick_done(100.0) != p.tick_done(100.0)  # NaN first, then 0.0
    # the clock went quiet: hold setpoints keep flowing on the wall clock, one period apart
    assert p.due(10, False, clock_seen=True, clock_quiet_s=0.6, mono=100.01) == ("", 10)
    assert p.due(10, False, clock_seen=True, clock_quiet_s=0.6, mono=100.021) == ("wall", 10)
    assert p.wait_s(0.2, 1.0, clock_seen=True, clock_quiet_s=0.6, mono=100.005) == pytest.approx(0.015)


def test_pacer_next_periods_camera_in_a_ticked_slot_takes_the_next_slot_at_once():
    """Sim time leading the stamps by about half a period puts two cameras in one now-slot: the
    second ticks at once in the next slot, at most one slot ahead, and a camera faster than the
    control rate still waits (the setpoint rate holds)."""
    P = 0.02
    p = Pacer(P)
    p.anchor(0.0)
    # camera 10 (stamp 0.20) seen at now 0.2101 (slot 11): it ticks slot 11
    assert p.camera_slot(p.slot(0.2101), 0.20) == 11
    p.take(11)
    p.tick_done(1.0, t_camera=0.20)
    # camera 11 (stamp 0.22) seen at now 0.2205, still slot 11: the next slot now, not at 0.23
    assert p.slot(0.2205) == 11 and p.camera_slot(11, 0.22) == 12
    assert p.due(12, camera_ready=True, clock_seen=True, clock_quiet_s=0.0, mono=1.02) == ("camera", 12)
    p.take(12)
    p.tick_done(1.02, t_camera=0.22)
    assert p.due(p.slot(0.2305), camera_ready=False, clock_seen=True, clock_quiet_s=0.0, mono=1.03) == ("", 12)  # no fill owed
    # never two slots ahead of now
    assert p.camera_slot(11, 0.24) is None
    # a camera half a period after the last (a 100 Hz camera) waits for its slot
    assert p.camera_slot(12, 0.23) is None
    assert p.camera_slot(13, 0.23) == 13
    # the stamp spacing that counts as the next period's camera: 3/4 of a period
    assert p.camera_slot(12, 0.22 + 0.74 * P) is None and p.camera_slot(12, 0.22 + 0.76 * P) == 13
