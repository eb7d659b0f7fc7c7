"""swarm_bridge.procs: real child processes (`python -c`), process groups, ready lines, ports."""

from __future__ import annotations

import os
import signal
import socket
import sys
import time

import pytest

from swarm_bridge.procs import ChildError, Supervisor, free_tcp_endpoint, free_tcp_port, free_udp_block

PY = sys.executable


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is not alive for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_gone(pid: int, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not _pid_alive(pid):
            return True
        time.sleep(0.01)
    return False


def test_ready_line_and_sigint_stop(tmp_path):
    # Python raises KeyboardInterrupt only if SIGINT was not ignored when it started (a test run
    # launched in the background by a non-interactive shell ignores it): install the handler
    code = ("import signal, sys, time\n"
            "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "print('hello: ready', flush=True)\n"
            "try:\n    time.sleep(60)\nexcept KeyboardInterrupt:\n    print('bye', flush=True); sys.exit(0)\n")
    with Supervisor(tmp_path) as sup:
        c = sup.start("one", [PY, "-c", code], ready="hello: ready", ready_timeout=10)
        assert c.running
        assert os.getpgid(c.pid) == c.pid  # own process group
        assert os.getsid(c.pid) == c.pid  # own session
        assert sup.exited_unexpectedly() == []
        codes = sup.stop([c], grace=5)
    assert codes["one"] == 0  # SIGINT handled -> clean exit
    log = (tmp_path / "one.log").read_text()
    assert "hello: ready" in log and "bye" in log


def test_ready_timeout_names_the_process_and_shows_its_log(tmp_path):
    code = "import time\nprint('starting up', flush=True)\ntime.sleep(60)\n"
    with Supervisor(tmp_path) as sup:
        t0 = time.monotonic()
        with pytest.raises(ChildError) as ei:
            sup.start("slowpoke", [PY, "-c", code], ready="never printed", ready_timeout=0.8)
        assert time.monotonic() - t0 < 8
        c = sup.get("slowpoke")
        assert not c.running  # stopped before the error was raised
    msg = str(ei.value)
    assert msg.startswith("slowpoke: not ready after 0.8 s")
    assert "starting up" in msg


def test_exit_before_ready_reports_code_and_stderr(tmp_path):
    code = "import sys\nsys.stderr.write('boom: bad flag\\n')\nsys.exit(2)\n"
    with Supervisor(tmp_path) as sup:
        with pytest.raises(ChildError) as ei:
            sup.start("bad", [PY, "-c", code], ready="ready", ready_timeout=10)
    assert "bad: exited with code 2 before it was ready" in str(ei.value)
    assert "boom: bad flag" in str(ei.value)


def test_sigkill_escalation_reaches_the_whole_group(tmp_path):
    # the leader ignores SIGINT and SIGTERM and spawns a grandchild that also ignores them
    code = ("import signal, subprocess, sys, time\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN); signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "g = subprocess.Popen([sys.executable, '-c', 'import signal, time; "
            "signal.signal(signal.SIGINT, signal.SIG_IGN); signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print(\"grandchild up\", flush=True); time.sleep(60)'])\n"
            "print('grandchild', g.pid, flush=True)\n"
            "time.sleep(60)\n")
    with Supervisor(tmp_path) as sup:
        c = sup.start("stubborn", [PY, "-c", code], ready="grandchild up", ready_timeout=15)
        gpid = int(next(l for l in (tmp_path / "stubborn.log").read_text().splitlines()
                        if l.startswith("grandchild ")).split()[1])
        assert _pid_alive(gpid) and os.getpgid(gpid) == c.pid
        t0 = time.monotonic()
        code_ = c.stop(grace=0.3)
        assert time.monotonic() - t0 < 5
    assert code_ == -signal.SIGKILL
    assert _wait_gone(gpid), "grandchild left behind"


def test_orphan_of_exited_leader_is_killed_by_stop_all(tmp_path):
    # leader exits on its own right away, its background grandchild keeps running in the group
    code = ("import subprocess, sys\n"
            "g = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
            "print('spawned', g.pid, flush=True)\n")
    sup = Supervisor(tmp_path)
    try:
        c = sup.start("leaver", [PY, "-c", code], ready="spawned", ready_timeout=10)
        gpid = int((tmp_path / "leaver.log").read_text().split("spawned")[1].split()[0])
        c.popen.wait(timeout=10)
        assert [x.name for x in sup.exited_unexpectedly()] == ["leaver"]
        with pytest.raises(ChildError, match="leaver: exited unexpectedly with code 0"):
            sup.check()
        assert _pid_alive(gpid)
    finally:
        sup.stop_all(grace=1)
    assert _wait_gone(gpid)


def test_stop_all_on_exception_leaves_no_child(tmp_path):
    code = "import time\nprint('up', flush=True)\ntime.sleep(60)\n"
    pids = []
    with pytest.raises(RuntimeError, match="body failed"):
        with Supervisor(tmp_path, grace=2) as sup:
            for k in range(3):
                pids.append(sup.start(f"c{k}", [PY, "-c", code], ready="up", ready_timeout=10).pid)
            raise RuntimeError("body failed")
    for pid in pids:
        assert _wait_gone(pid)


def test_restart_appends_to_the_same_log(tmp_path):
    code = "import sys\nprint('run', sys.argv[1], flush=True)\n"
    with Supervisor(tmp_path) as sup:
        sup.start("r", [PY, "-c", code, "1"], ready="run 1", ready_timeout=10)
        sup.start("r", [PY, "-c", code, "2"], ready="run 2", ready_timeout=10)
        assert sup.get("r").argv[-1] == "2"
    text = (tmp_path / "r.log").read_text()
    assert "run 1" in text and "run 2" in text


def test_free_udp_block_is_bindable_and_outside_ephemeral_range():
    n = 16
    base = free_udp_block(n)
    lo, hi = (int(x) for x in open("/proc/sys/net/ipv4/ip_local_port_range").read().split())
    assert base + n - 1 < lo or base > hi
    socks = []
    try:
        for port in range(base, base + n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", port))
    finally:
        for s in socks:
            s.close()


def test_free_udp_block_skips_a_taken_port():
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        held.bind(("127.0.0.1", 0))
        taken = held.getsockname()[1]

        class _Rng:  # first candidate overlaps the held port, the second one is clear
            def __init__(self):
                self.calls = 0

            def randrange(self, lo, hi):
                self.calls += 1
                return taken - 2 if self.calls == 1 else lo + 37

        base = free_udp_block(4, rng=_Rng())
        assert not (base <= taken < base + 4)
    finally:
        held.close()


def test_free_tcp_endpoint_format():
    ep = free_tcp_endpoint()
    assert ep.startswith("tcp/127.0.0.1:")
    port = int(ep.rsplit(":", 1)[1])
    assert 0 < port < 65536
    with socket.socket() as s:
        s.bind(("127.0.0.1", free_tcp_port()))
