"""Real-time scheduling of the latency path: SCHED_FIFO, as PX4 and ROS 2 run their control loops.

On a machine with more runnable threads than cores, a woken thread under the normal scheduler
(CFS) waits for its share of a core behind whatever else is runnable; every hop of camera ->
bus -> agent -> setpoint pays that wait. A SCHED_FIFO thread preempts every normal thread the
moment it wakes, so only its own work and the other real-time threads stand in its way. The
kernel's real-time throttling (/proc/sys/kernel/sched_rt_runtime_us, 95 % of each second by
default) keeps a runaway real-time loop from taking a whole CPU.

The policy is per thread; a thread started afterwards inherits its creator's (glibc's
pthread_create default), so setting it before a zenoh session opens covers zenoh's threads too.
It needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority (`ulimit -r`); without either
the process says so on one line and runs at normal priority.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Iterator

__all__ = ["PRIORITY_RANGE", "BASE_RANGE", "SITL_STAGE", "HUB_STAGE", "AGENT_STAGE", "pipeline_priority", "realtime", "realtime_threads"]

PRIORITY_RANGE = (1, 99)  # SCHED_FIFO's static priorities on Linux
# a rehearsal's camera -> setpoint path, in order: each stage preempts the one before it, so a
# message already made is carried on before the next one is made (the SITL's next tick waits
# for the agent's send, not the other way round)
SITL_STAGE, HUB_STAGE, AGENT_STAGE = 0, 1, 2
BASE_RANGE = (PRIORITY_RANGE[0], PRIORITY_RANGE[1] - AGENT_STAGE)


def pipeline_priority(base: int | None, stage: int) -> int | None:
    """The SCHED_FIFO priority of `stage` of a rehearsal run at `--rt-priority base` (None: none)."""
    return None if base is None else base + stage


def realtime(priority: int | None, who: str) -> bool:
    """Run the whole process SCHED_FIFO at `priority`: every thread it has (numpy's BLAS workers
    start at import), and by inheritance every thread it starts from now on (`chrt -a`).

    None: leave the scheduling as it is. Returns whether the policy is in effect; when the
    kernel refuses it, one line on stderr names `who` and the reason."""
    if not _fifo(priority, who):
        return False
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
        except OSError:  # a thread that ended meanwhile
            pass
    return True


def _fifo(priority: int | None, who: str) -> bool:
    """SCHED_FIFO for the calling thread (and the threads it starts from now on)."""
    if priority is None:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:  # AttributeError: no SCHED_FIFO on this platform
        reason = "not permitted (needs CAP_SYS_NICE or ulimit -r >= the priority)" if isinstance(e, PermissionError) else str(e)
        print(f"{who}: --rt-priority {priority}: {reason}; running at normal priority", file=sys.stderr, flush=True)
        return False
    return True


@contextmanager
def realtime_threads(priority: int | None, who: str) -> Iterator[bool]:
    """Threads started inside the block run SCHED_FIFO at `priority`; the calling thread gets
    its own policy back on leaving (a router's threads real-time, the Python around it not)."""
    if priority is None:
        yield False
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    applied = _fifo(priority, who)
    try:
        yield applied
    finally:
        if applied:
            os.sched_setscheduler(0, policy, param)
