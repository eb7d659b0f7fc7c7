"""Child processes of the tests that run the real CLI or autopilot SITL builds: stopping them on
every path, and checking that none of them outlives the test."""

from __future__ import annotations

import os
import signal
import subprocess


def communicate_and_stop(proc: subprocess.Popen, timeout: float, grace_s: float = 120.0) -> tuple[str, str]:
    """proc.communicate(timeout) -> (stdout, stderr); if it is still running after that (it hung,
    or the test failed): SIGTERM, so its own stop path runs (its children notice a dead parent
    and stop themselves), and SIGKILL to its process group (started with start_new_session)
    if that hangs for grace_s too."""
    try:
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=grace_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)


def autopilot_pids(binaries=("arducopter", "px4")) -> set[int]:
    """PIDs of the running processes whose executable is one of the autopilot `binaries`
    (compare a set taken before a test with one after: what is new was left behind)."""
    ends = tuple("/" + b for b in binaries)
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                exe = os.readlink(f"/proc/{d}/exe")
            except OSError:
                continue
            if exe.endswith(ends):
                out.add(int(d))
    return out
