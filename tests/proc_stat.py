"""A process's threads as /proc shows them (Linux): the one reader of the tests and benchmarks.

`threads(pid)` -> {tid: (name, fields)}, fields being the stat fields after the name (fields[0]
is field 3, `state`; proc(5) numbers them from 1), so utime and stime (fields 14 and 15) are
fields[11] and fields[12], the real-time priority and the policy (40 and 41) fields[37] and
fields[38]. A thread that ends while it is read is left out.
"""

from __future__ import annotations

import os

CLK_TCK = os.sysconf("SC_CLK_TCK")


def stat_of(path: str) -> tuple[str, list[str]] | None:
    """(name, fields after it) of a /proc .../stat file; None if it is gone."""
    try:
        with open(path) as f:
            st = f.read()
    except OSError:
        return None
    return st[st.index("(") + 1:st.rindex(")")], st.rsplit(")", 1)[1].split()


def threads(pid: int | str = "self") -> dict[int, tuple[str, list[str]]]:
    """{tid: (name, stat fields after the name)} of every thread of pid (none if it is gone)."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return {}
    out = {}
    for tid in tids:
        got = stat_of(f"/proc/{pid}/task/{tid}/stat")
        if got is not None:
            out[int(tid)] = got
    return out


def cpu_ticks(fields: list[str]) -> int:
    """utime + stime in clock ticks (CLK_TCK a second)."""
    return int(fields[11]) + int(fields[12])


def process_cpu_s(pid: int) -> float:
    """utime + stime of every thread of pid, seconds (0 if it is gone)."""
    got = stat_of(f"/proc/{pid}/stat")
    return cpu_ticks(got[1]) / CLK_TCK if got is not None else 0.0
