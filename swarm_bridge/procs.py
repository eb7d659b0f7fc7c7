"""Process supervision for the rehearsal: start, wait for ready, detect exits, stop by process group.

Every child runs in its own session (`start_new_session=True`), so its process group id equals
its pid and a signal to the group reaches whatever it spawned (the rerun wrapper's Rust binary,
for instance). stdout and stderr go, interleaved, to `<run_dir>/<name>.log`; readiness is a line
on stdout matched by a substring, found by tailing that file (no pipes, so a chatty child can
never block on a full pipe buffer).

Only groups this module started are ever signalled: a `Child` signals `os.killpg(pid)` only while
it is known to be ours (the kernel never reuses a pid that is still a live process group id, so
the group of a reaped leader cannot belong to anyone else while members remain).

Stop path: SIGINT to the group, wait `grace`; SIGTERM, wait `grace`; SIGKILL. `Supervisor` is a
context manager whose `__exit__` stops every child still running, in reverse start order unless
told otherwise, so teardown happens even when the body raises.

Free ports: `free_udp_block(n)` finds n consecutive free UDP ports on 127.0.0.1 below the kernel's
ephemeral range (so the ephemeral source ports of `udpout:` links cannot collide with them);
`free_tcp_port()` / `free_tcp_endpoint()` bind port 0 and release it.
"""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

__all__ = [
    "ChildError",
    "Child",
    "Supervisor",
    "free_udp_block",
    "free_tcp_port",
    "free_tcp_endpoint",
    "StartStop",
    "stop_on_signals",
    "tail",
]


class ChildError(RuntimeError):
    """A child failed to start, was not ready in time, or exited unexpectedly.

    str(err) names the child and ends with the last lines of its log.
    """

    def __init__(self, name: str, problem: str, log_tail: str = ""):
        self.name = name
        self.problem = problem
        self.log_tail = log_tail
        msg = f"{name}: {problem}"
        if log_tail:
            msg += "\n--- last lines of its log ---\n" + log_tail
        super().__init__(msg)


def tail(path: str | Path, lines: int = 20, max_bytes: int = 64_000) -> str:
    """The last `lines` lines of a text file ("" if it does not exist)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            data = f.read()
    except OSError:
        return ""
    text = data.decode("utf-8", errors="replace")
    return "\n".join(text.splitlines()[-lines:])


@dataclass
class Child:
    """One started process: its name, argv, Popen, log file and stop state."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path
    started_wall: float
    stopping: bool = False
    _log_offset: int = 0
    _partial: bytes = b""
    lines_seen: list[str] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        """Exit code, or None while running (reaps the child when it has exited)."""
        return self.popen.poll()

    @property
    def running(self) -> bool:
        return self.popen.poll() is None

    def tail(self, lines: int = 20) -> str:
        return tail(self.log_path, lines)

    def new_lines(self) -> list[str]:
        """Complete lines appended to the log since the last call (stdout and stderr interleaved)."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(self._log_offset)
                data = f.read()
        except OSError:
            return []
        if not data:
            return []
        self._log_offset += len(data)
        data = self._partial + data
        parts = data.split(b"\n")
        self._partial = parts.pop()
        return [p.decode("utf-8", errors="replace").rstrip("\r") for p in parts]

    def wait_ready(self, ready: str, timeout: float) -> str:
        """Block until a log line contains `ready`; returns that line.

        Raises ChildError (with the log tail) if the child exits first or `timeout` s pass.
        """
        deadline = time.monotonic() + timeout
        delay = 0.005
        while True:
            for line in self.new_lines():
                if ready in line:
                    return line
            code = self.poll()
            if code is not None:
                for line in self.new_lines():  # lines written just before exit
                    if ready in line:
                        return line
                raise ChildError(self.name, f"exited with code {code} before it was ready "
                                            f"(waited for {ready!r})", self.tail())
            if time.monotonic() >= deadline:
                raise ChildError(self.name, f"not ready after {timeout:g} s (waited for {ready!r} "
                                            f"on stdout; log {self.log_path})", self.tail())
            time.sleep(delay)
            delay = min(delay * 1.5, 0.05)

    def signal_group(self, sig: int) -> bool:
        """Send `sig` to the child's process group; False if the group no longer exists."""
        try:
            os.killpg(self.popen.pid, sig)
            return True
        except ProcessLookupError:
            return False
        except PermissionError:  # pragma: no cover - a pid we do not own: never ours to signal
            return False

    def group_alive(self) -> bool:
        """True while any process of the child's group exists (leader or descendants)."""
        try:
            os.killpg(self.popen.pid, 0)
            return True
        except (ProcessLookupError, PermissionError):
            return False

    def stop(self, grace: float = 5.0, first: int = signal.SIGINT) -> int | None:
        """Stop the child's whole group: `first` (SIGINT), then SIGTERM, then SIGKILL.

        Each escalation waits up to `grace` s for the leader to exit. Returns the leader's exit
        code. Members left in the group after the leader exits get SIGKILL too: no orphans.
        """
        self.stopping = True
        for sig in (first, signal.SIGTERM, signal.SIGKILL):
            if self.poll() is not None:
                break
            if not self.signal_group(sig):
                break
            try:
                self.popen.wait(timeout=grace if sig != signal.SIGKILL else 10.0)
                break
            except subprocess.TimeoutExpired:
                continue
        code = self.poll()
        if code is None:  # cannot happen after SIGKILL unless the kernel is wedged
            code = self.popen.wait()
        # descendants that outlived their leader (a wrapper's grandchild): give them a moment
        deadline = time.monotonic() + min(grace, 1.0)
        while self.group_alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        if self.group_alive():
            self.signal_group(signal.SIGKILL)
        return code


class Supervisor:
    """Starts children into `run_dir`, watches them, stops them all on exit.

    with Supervisor(run_dir) as sup:
        sitl = sup.start("sitl", [...], ready="swarm-sitl: ready", ready_timeout=20)
        ...
        sup.check()            # raises ChildError if a child exited that was not being stopped
    # every child still running is stopped here, even if the body raised
    """

    def __init__(self, run_dir: str | Path, env: dict[str, str] | None = None, grace: float = 5.0):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ if env is None else env)
        self.grace = grace
        self.children: list[Child] = []

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()

    def start(self, name: str, argv: Sequence[str], ready: str | None = None, ready_timeout: float = 30.0,
              env: dict[str, str] | None = None, cwd: str | Path | None = None) -> Child:
        """Start `argv` as `name` in a new session; wait for `ready` on stdout if given.

        The log file is `<run_dir>/<name>.log` (appended to, so a restarted child keeps its
        history). On a start or readiness failure the child is stopped before ChildError is raised.
        """
        log_path = self.run_dir / f"{name}.log"
        full_env = dict(self.env)
        if env:
            full_env.update(env)
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        with open(log_path, "ab") as log:
            offset = log.tell()
            try:
                popen = subprocess.Popen(
                    list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    env=full_env, cwd=cwd, start_new_session=True, close_fds=True,
                )
            except OSError as e:
                raise ChildError(name, f"cannot start {argv[0]!r}: {e}") from None
        child = Child(name=name, argv=list(argv), popen=popen, log_path=log_path,
                      started_wall=time.time(), _log_offset=offset)
        self.children.append(child)
        if ready is not None:
            try:
                child.wait_ready(ready, ready_timeout)
            except ChildError:
                child.stop(grace=min(self.grace, 2.0))
                raise
        return child

    def get(self, name: str) -> Child:
        """The most recently started child called `name`."""
        for c in reversed(self.children):
            if c.name == name:
                return c
        raise KeyError(name)

    def running(self) -> list[Child]:
        return [c for c in self.children if c.running]

    def exited_unexpectedly(self) -> list[Child]:
        """Children that exited while nobody was stopping them."""
        return [c for c in self.children if not c.stopping and c.poll() is not None]

    def check(self, names: Iterable[str] | None = None) -> None:
        """Raise ChildError for the first child (optionally among `names`) that exited unexpectedly."""
        wanted = None if names is None else set(names)
        for c in self.exited_unexpectedly():
            if wanted is None or c.name in wanted:
                raise ChildError(c.name, f"exited unexpectedly with code {c.poll()}", c.tail())

    def stop(self, children: Iterable[Child], grace: float | None = None, first: int = signal.SIGINT) -> dict[str, int | None]:
        """Stop several children concurrently: signal all, then wait; escalate for the laggards."""
        children = [c for c in children]
        grace = self.grace if grace is None else grace
        for c in children:
            c.stopping = True
        codes: dict[str, int | None] = {}
        for sig in (first, signal.SIGTERM, signal.SIGKILL):
            alive = [c for c in children if c.poll() is None]
            if not alive:
                break
            for c in alive:
                c.signal_group(sig)
            deadline = time.monotonic() + (grace if sig != signal.SIGKILL else 10.0)
            while time.monotonic() < deadline and any(c.poll() is None for c in alive):
                time.sleep(0.01)
        for c in children:
            codes[c.name] = c.stop(grace=0.5)  # reaps, and SIGKILLs leftover group members
        return codes

    def stop_all(self, grace: float | None = None) -> dict[str, int | None]:
        """Stop every child, most recently started first; leftovers of exited groups too."""
        return self.stop(list(reversed(self.children)), grace=grace)


# ---------------------------------------------------------------- free ports on 127.0.0.1

def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


class StartStop:
    """`with x:` runs x.start() (which returns x), then x.stop() on exit; if start() fails half-way,
    stop() undoes the partial setup before the error propagates (stop() must be safe to call
    twice, and on a half-started object)."""

    def __enter__(self):
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()


@contextmanager
def stop_on_signals(on_stop: Callable[[], None] | None = None) -> Iterator[threading.Event]:
    """An Event that SIGINT and SIGTERM set, calling on_stop() too (one stop path for both
    signals); the previous handlers come back on exit."""
    stop = threading.Event()

    def handler(signum, frame) -> None:
        stop.set()
        if on_stop is not None:
            on_stop()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def free_udp_block(n: int, host: str = "127.0.0.1", attempts: int = 200, rng: random.Random | None = None) -> int:
    """A base port such that base .. base+n-1 are all free for UDP on `host` right now.

    Candidates are drawn below the ephemeral range (ports the kernel hands out for port 0 and
    for the source side of `udpout:` links), each probed by binding all n ports at once.
    The ports are released before returning: the caller binds them promptly.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = rng or random.Random()
    eph_lo, eph_hi = _ephemeral_range()
    lo, hi = (10000, eph_lo - n) if eph_lo - n > 12000 else (eph_hi + 1, 65535 - n)
    for _ in range(attempts):
        base = rng.randrange(lo, hi)
        socks: list[socket.socket] = []
        try:
            for port in range(base, base + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports found on {host} after {attempts} attempts")


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` right now (bind port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A zenoh endpoint `tcp/<host>:<free port>`."""
    return f"tcp/{host}:{free_tcp_port(host)}"


def python_argv(module_or_script: str, *args: str) -> list[str]:
    """argv that runs the current interpreter with `-m module` (the console scripts' equivalent)."""
    return [sys.executable, "-m", module_or_script, *args]
