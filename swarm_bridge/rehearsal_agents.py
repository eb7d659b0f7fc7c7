"""The agents' processes of one rehearsal: `AgentProcesses` (re)starts the process of an agent
(alone, or hosted with its group: swarm_bridge.agent_hosts), waits for their bus liveliness
tokens and ready lines (restarting an agent whose lifecycle failed), and keeps which agents
exited on their own.
"""

from __future__ import annotations

import time
from typing import Callable

from swarm_bridge import procs
from swarm_bridge.agent_hosts import ReadyLines, child_name
from swarm_bridge.bus import keys

from .rehearsal_children import agent_ready_line


class AgentProcesses:
    """groups: the agents' ids per process; argv(i): the command line of agent i's process;
    `sup` is the run's Supervisor, set when the run starts."""

    def __init__(self, groups: list[list[int]], argv: Callable[[int], list[str]], ready_timeout: float):
        self.groups = groups
        self.group_of = {i: g for g in groups for i in g}
        self.argv = argv
        self.ready_timeout = ready_timeout
        self.sup: procs.Supervisor | None = None
        self.restarts = 0
        self.dead: dict[str, int | None] = {}  # agents that exited on their own (not restarted): exit code
        self._ready_lines = ReadyLines()

    def start(self, i: int, wait: bool = True, timeout: float | None = None) -> procs.Child:
        """(Re)start the process of agent i (and of the agents hosted with it); wait for its
        ready line if `wait`."""
        ids = self.group_of[i]
        name = child_name(ids)
        timeout = timeout or self.ready_timeout
        ready = agent_ready_line(i) if wait and len(ids) == 1 else None
        self.dead.pop(name, None)
        for c in self.sup.children:  # an exited predecessor is superseded, not "unexpected" any more
            if c.name == name and c.poll() is not None:
                c.stopping = True
        child = self.sup.start(name, self.argv(i), ready=ready, ready_timeout=timeout)
        if wait and len(ids) > 1:
            for j in ids:
                self._ready_lines.wait(child, j, timeout)
        return child

    def get(self, i: int) -> procs.Child:
        """The process running agent i (its own, or its host's)."""
        return self.sup.get(child_name(self.group_of[i]))

    def children(self) -> list[procs.Child]:
        return [c for c in self.sup.children if c.name.startswith("agent")]

    def wait_alive(self, hub, run_id: str, ids: list[int], timeout: float, stopped: Callable[[], bool]) -> None:
        """Until the liveliness tokens of agents `ids` are on `hub` (their bus sessions are open);
        ChildError if one exits first or after `timeout` s; returns early once stopped()."""
        from swarm_bridge.bus.session import LivelinessWatcher

        want = {keys.alive_agent(run_id, i) for i in ids}
        with LivelinessWatcher(hub, keys.alive_all(run_id)) as w:
            deadline = time.monotonic() + timeout
            while not want <= w.alive:
                if time.monotonic() > deadline:
                    missing = sorted(keys.agent_from_key(k) for k in want - w.alive)
                    c = self.get(missing[0])
                    raise procs.ChildError(c.name, f"no bus liveliness token after {timeout:g} s", c.tail())
                for i in ids:
                    c = self.get(i)
                    if c.poll() is not None:
                        raise procs.ChildError(c.name, f"exited with code {c.poll()} during start-up", c.tail())
                if stopped():
                    return
                w.wait(lambda alive: want <= alive, 0.1)

    def wait_ready(self, retries: int, idle: Callable[[], bool], note: Callable[[str], None]) -> bool:
        """Until every agent printed its ready line (its control loop runs). An agent whose
        lifecycle failed (exit 1: mode or arming refused, e.g. a CPU stall at high speedup let
        PX4's offboard timeout lapse) is restarted up to `retries` times, each restart told to
        note(text). idle() runs between polls (pump the monitor, check the other children) and
        returns True to stop waiting: -> False then, True when all are ready."""
        deadline = time.monotonic() + self.ready_timeout
        for i in sorted(self.group_of):
            child = self.get(i)
            left = retries
            while True:
                if idle():
                    return False
                try:
                    if len(self.group_of[i]) > 1:
                        self._ready_lines.wait(child, i, timeout=0.05)
                    else:
                        child.wait_ready(agent_ready_line(i), timeout=0.05)
                    break
                except procs.ChildError as e:
                    code = child.poll()
                    if code == 1 and left > 0 and time.monotonic() < deadline:
                        left -= 1
                        self.restarts += 1
                        note(f"{child.name} failed to start "
                             f"({e.log_tail.splitlines()[-1] if e.log_tail else code}): restarting")
                        child = self.start(i, wait=False)
                        continue
                    if code is not None or time.monotonic() > deadline:
                        raise procs.ChildError(e.name, e.problem if code is not None else
                                               f"not ready after {self.ready_timeout:g} s", e.log_tail) from None
        return True

    def wait_flying(self, timeout: float, failed: Callable[[], set[int]], idle: Callable[[], bool]) -> bool:
        """Until every agent of a whole flight printed its ready line (it flies the formation) or
        failed() (out of the mission: the run goes on without it); ChildError if an agent exits
        or after `timeout` s. idle() runs between polls (it raises what ends the start-up) and
        returns True to stop waiting: -> False then, True otherwise."""
        deadline = time.monotonic() + timeout
        pending = set(self.group_of)
        while True:
            if idle():
                return False
            for i in sorted(pending):
                child = self.get(i)
                try:
                    child.wait_ready(agent_ready_line(i), timeout=0.0)
                    pending.discard(i)
                except procs.ChildError as e:
                    if child.poll() is not None:
                        raise procs.ChildError(e.name, e.problem, e.log_tail) from None
            if pending <= failed():
                return True
            if time.monotonic() > deadline:
                c = self.get(min(pending))
                raise procs.ChildError(c.name, f"not flying the formation after {timeout:g} s", c.tail())
            time.sleep(0.05)
