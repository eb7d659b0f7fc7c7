"""How a rehearsal places its agents in processes: k agents per process (swarm_bridge.agent.host).

One process per vehicle is the default and what runs on a companion computer. A large rehearsal
on few cores hosts several agents per process: `agent_groups(n, k)` cuts the ids into
consecutive groups of k (a group of one is a plain `swarm-bridge agent --id`), `auto_k(n, cores)`
picks k from the swarm size and the cores, and `ReadyLines` waits for each hosted agent's ready
line in its host's log.
"""

from __future__ import annotations

import math
import re
import time

from . import procs

__all__ = ["AUTO_ALONE_MAX", "auto_k", "agent_groups", "child_name", "ReadyLines"]

# up to this many vehicles every agent keeps its own process under `auto`: hosting saves
# per-process overhead (interpreter, zenoh session, wake-ups), which matters only when there are
# many processes per core
AUTO_ALONE_MAX = 16
_READY = re.compile(r"swarm-bridge agent (\d+): ready")


def auto_k(n: int, cores: int) -> int:
    """Agents per process for `--agents-per-process auto`: 1 up to AUTO_ALONE_MAX vehicles, else
    enough agents per process for two processes per core (the GIL serializes one process's
    agents; two per core keep every core busy while one process waits)."""
    if n <= AUTO_ALONE_MAX:
        return 1
    return max(1, math.ceil(n / (2 * max(1, cores))))


def agent_groups(n: int, k: int) -> list[list[int]]:
    """Agent ids 0..n-1 in consecutive groups of k (the last may be smaller)."""
    k = max(1, int(k))
    return [list(range(a, min(a + k, n))) for a in range(0, n, k)]


def child_name(ids: list[int]) -> str:
    """The supervisor's name of the process running `ids`: agent3, or agents0-9 for a host."""
    return f"agent{ids[0]}" if len(ids) == 1 else f"agents{ids[0]}-{ids[-1]}"


class ReadyLines:
    """Each hosted agent prints `swarm-bridge agent <i>: ready` into its host's log; the lines
    of one log are read once, so the ids seen are kept per child."""

    def __init__(self) -> None:
        self._seen: dict[int, set[int]] = {}

    def wait(self, child: procs.Child, i: int, timeout: float) -> None:
        """Until agent i's ready line is in child's log; ChildError if it exits or times out."""
        seen = self._seen.setdefault(id(child), set())
        deadline = time.monotonic() + timeout
        while True:
            for line in child.new_lines():
                m = _READY.search(line)
                if m:
                    seen.add(int(m.group(1)))
            if i in seen:
                return
            code = child.poll()
            if code is not None:
                raise procs.ChildError(child.name, f"exited with code {code} before agent {i} was ready", child.tail())
            if time.monotonic() >= deadline:
                raise procs.ChildError(child.name, f"agent {i} not ready after {timeout:g} s (log {child.log_path})",
                                       child.tail())
            time.sleep(min(0.01, max(0.0, deadline - time.monotonic())))
