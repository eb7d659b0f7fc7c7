"""Helpers for tests and benchmarks that run a SITL against real UDP peers.

- `free_udp_base(n)`: a base port with n consecutive free UDP ports on 127.0.0.1 (checked by
  binding them all), never a fixed port.
- `SitlProcess`: spawn `swarm-sitl` in its own process group, wait for its ready line, and stop
  it (SIGTERM to the group, SIGKILL after a grace period) when the `with` block ends.
- `SitlThread`: an in-process `Sitl` running in a background thread (fast start, same World
  object visible to the test).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from swarm_bridge.procs import free_udp_block

__all__ = ["free_udp_base", "SitlProcess", "SitlThread", "sitl_command"]


def free_udp_base(n: int, host: str = "127.0.0.1", tries: int = 200) -> int:
    """A base port b such that UDP b .. b+n-1 are all bindable right now on `host`."""
    return free_udp_block(n, host, attempts=tries, rng=random.Random(os.getpid() ^ time.monotonic_ns()))


def sitl_command(*args: str) -> list[str]:
    """argv running swarm-sitl with this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "sitl.cli", *args]


class SitlProcess:
    """`with SitlProcess("cube8", "--base-port", str(p)) as sp:` -> sp.proc, sp.ready_line.

    Raises RuntimeError (with the process's stderr) if it exits before printing its ready line.
    `cwd`: the source tree whose `sitl` runs (`python -m` puts it first on sys.path; default:
    this one), e.g. a benchmark comparing two trees.
    """

    def __init__(self, *args: str, timeout: float = 20.0, env: dict | None = None, cwd: str | None = None):
        self.args = [str(a) for a in args]
        self.timeout = timeout
        self.env = env
        self.cwd = str(Path(__file__).resolve().parent.parent) if cwd is None else str(cwd)
        self.proc: subprocess.Popen | None = None
        self.ready_line = ""
        self._err: list[str] = []
        self._out: list[str] = []
        self._readers: list[threading.Thread] = []

    @property
    def stderr_text(self) -> str:
        """Everything the process wrote to stderr so far (drained by a reader thread)."""
        return "".join(self._err)

    @property
    def stdout_lines(self) -> list[str]:
        """Lines written to stdout after the ready line."""
        return list(self._out)

    def _drain(self, stream, sink: list) -> None:
        try:
            for line in stream:
                sink.append(line)
        except (ValueError, OSError):
            pass

    def __enter__(self) -> "SitlProcess":
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc = subprocess.Popen(
            sitl_command(*self.args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=True, env=env, cwd=self.cwd,
        )
        # drain stderr from the start (a full pipe would block the SITL), stdout after the ready line
        t = threading.Thread(target=self._drain, args=(self.proc.stderr, self._err), daemon=True)
        t.start()
        self._readers.append(t)
        try:
            deadline = time.monotonic() + self.timeout
            line = ""
            # readline blocks; a watchdog kills the process if it never becomes ready
            timer = threading.Timer(self.timeout, self._kill)
            timer.start()
            try:
                line = self.proc.stdout.readline()
            finally:
                timer.cancel()
            if not line.startswith("swarm-sitl: ready") or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"swarm-sitl did not become ready: {line!r} {self.stderr_text!r}")
            self.ready_line = line.strip()
            t = threading.Thread(target=self._drain, args=(self.proc.stdout, self._out), daemon=True)
            t.start()
            self._readers.append(t)
        except BaseException:
            self.stop()
            raise
        return self

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def stop(self, sig: int = signal.SIGTERM, grace: float = 5.0) -> int | None:
        """Signal our process group, wait, SIGKILL after `grace` s. Returns the exit code."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                pass
            try:
                p.wait(grace)
            except subprocess.TimeoutExpired:
                self._kill()
                p.wait()
        for t in self._readers:
            t.join(2.0)
        return p.returncode

    def __exit__(self, *exc) -> None:
        self.stop()


class SitlThread:
    """Run a `sitl.server.Sitl` in a daemon thread: `with SitlThread(sitl) as st: ...`."""

    def __init__(self, sitl, duration: float | None = None):
        self.sitl = sitl
        self.duration = duration
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def _run(self) -> None:
        try:
            self.sitl.run(self.duration)
        except BaseException as e:  # surfaced by __exit__
            self.error = e

    def __enter__(self) -> "SitlThread":
        if not self.sitl.socks:
            self.sitl.bind()
        self.thread = threading.Thread(target=self._run, name="sitl", daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.sitl.stop()
        if self.thread is not None:
            self.thread.join(5.0)
        self.sitl.close()
        if self.error is not None and exc[0] is None:
            raise self.error
