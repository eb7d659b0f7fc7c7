"""SCHED_FIFO for the latency path (swarm_bridge.realtime, `--rt-priority`): the policy reaches
the threads started afterwards, a refusal is one line and a normal-priority run, and a rehearsal
puts its agents, its SITL and its hub's router threads (not the hub's own Python) in it.

Each case runs in a child process, so the test runner's own scheduling never changes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from child_procs import communicate_and_stop
import proc_stat

ROOT = Path(__file__).resolve().parents[1]
SCHED_OTHER, SCHED_FIFO = 0, 1  # /proc/<pid>/task/<tid>/stat field 41


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))


# the child may not raise its priority: no real-time rlimit, and not root (root keeps
# CAP_SYS_NICE whatever the rlimit); after the imports, which a nobody may not be able to read
UNPRIVILEGED = """
import resource
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
if os.geteuid() == 0:
    os.setgid(65534)
    os.setuid(65534)
"""


def _permitted() -> bool:
    return _run("import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))").returncode == 0


PROBE = """
import os, threading, sys
from swarm_bridge.realtime import realtime, realtime_threads

def policy_of_new_thread():
    out = []
    t = threading.Thread(target=lambda: out.append(os.sched_getscheduler(threading.get_native_id())))
    t.start(); t.join()
    return out[0]

{body}
"""


def test_realtime_puts_every_thread_of_the_process_in_sched_fifo():
    if not _permitted():  # the refusal path is what this machine can show; test_refused_... covers it
        r = _run(PROBE.format(body="print(realtime(7, 'probe'))"))
        assert r.stdout.split() == ["False"] and "probe: --rt-priority 7: not permitted" in r.stderr
        return
    r = _run(PROBE.format(body="""
go, tid = threading.Event(), []
before = threading.Thread(target=lambda: (tid.append(threading.get_native_id()), go.wait()))
before.start()
while not tid:
    pass
print(realtime(None, 'probe'), os.sched_getscheduler(0))
print(realtime(7, 'probe'), os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, policy_of_new_thread(),
      os.sched_getscheduler(tid[0]))
go.set()
"""))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", str(os.SCHED_OTHER), "True", str(os.SCHED_FIFO), "7", str(os.SCHED_FIFO),
                                str(os.SCHED_FIFO)]
    assert r.stderr == ""


def test_realtime_threads_gives_the_caller_its_policy_back():
    if not _permitted():
        r = _run(PROBE.format(body="""
with realtime_threads(7, 'probe') as ok:
    print(ok, policy_of_new_thread())
"""))
        assert r.stdout.split() == ["False", str(os.SCHED_OTHER)] and r.stderr.count("\n") == 1
        return
    r = _run(PROBE.format(body="""
with realtime_threads(7, 'probe') as ok:
    print(ok, os.sched_getscheduler(0), policy_of_new_thread())
print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, policy_of_new_thread())
with realtime_threads(None, 'probe') as ok:
    print(ok, policy_of_new_thread())
"""))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", str(os.SCHED_FIFO), str(os.SCHED_FIFO),
                                str(os.SCHED_OTHER), "0", str(os.SCHED_OTHER), "False", str(os.SCHED_OTHER)]


def test_refused_realtime_is_one_line_and_a_normal_priority_run():
    r = _run(PROBE.format(body=UNPRIVILEGED + """
print(realtime(10, 'swarm-bridge agent'), os.sched_getscheduler(0), policy_of_new_thread())
"""))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", str(os.SCHED_OTHER), str(os.SCHED_OTHER)]
    assert r.stderr.splitlines() == ["swarm-bridge agent: --rt-priority 10: not permitted (needs CAP_SYS_NICE or "
                                     "ulimit -r >= the priority); running at normal priority"]


def _descendants(pid: int) -> set[int]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            got = proc_stat.stat_of(f"/proc/{d}/stat")
            if got is not None:
                kids.setdefault(int(got[1][1]), []).append(int(d))  # field 4: ppid
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _policies(pid: int) -> dict[str, tuple[int, int]]:
    """{thread name: (policy, real-time priority)} of a process's threads (a name that repeats
    keeps the highest)."""
    out: dict[str, tuple[int, int]] = {}
    for tid, (name, fields) in proc_stat.threads(pid).items():
        got = (int(fields[38]), int(fields[37]))  # fields 41 and 40
        key = name if tid != pid else "<main>"
        out[key] = max(out.get(key, got), got)
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.timeout(180)
def test_rehearse_rt_priority_runs_agents_sitl_and_router_threads_sched_fifo(tmp_path):
    """`swarm-bridge rehearse tetra4 --rt-priority 5`: while it runs, every thread of the SITL is
    SCHED_FIFO 5 and of every agent process 7, the rehearse process has router threads at 6 and a
    normal main thread, the recorder is normal; the run converges as without it."""
    permitted = _permitted()
    proc = subprocess.Popen([sys.executable, "-m", "swarm_bridge.cli", "rehearse", "tetra4", "--rt-priority", "5",
                             "--until-converged", "1", "--json", "--quiet", "--run-dir", str(tmp_path / "run"),
                             "--rrd", str(tmp_path / "r.rrd")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), start_new_session=True)
    seen: dict[str, dict[str, int]] = {}
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline and not seen:
            time.sleep(0.2)
            logs = [f.read_text(errors="replace") for f in (tmp_path / "run").glob("*.log")]
            if sum(": ready" in t and "swarm-bridge agent" in t for t in logs) < 4:
                continue  # every agent in control: every process past its start-up
            for pid in _descendants(proc.pid):
                cmd = _cmdline(pid)
                kind = "agent" if " agent " in cmd else "sitl" if "swarm-sitl" in cmd or "sitl.cli" in cmd else \
                    "record" if " record " in cmd else None
                if kind:
                    seen[f"{kind}{pid}"] = _policies(pid)
            seen["rehearse"] = _policies(proc.pid)
        out, err = communicate_and_stop(proc, timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(out)
    assert summary["converged"] and summary["failsafe_events"] == 0
    assert [sum(k.startswith(w) for k in seen) for w in ("agent", "sitl", "record")] == [4, 1, 1], seen
    normal = (SCHED_OTHER, 0)
    fifo = (lambda prio: (SCHED_FIFO, prio)) if permitted else (lambda prio: normal)
    for kind, threads in seen.items():
        want = {"agent": fifo(7), "sitl": fifo(5), "record": normal}.get(kind.rstrip("0123456789"))
        if want is not None:
            assert set(threads.values()) == {want}, (kind, threads)
    hub = seen["rehearse"]
    assert hub["<main>"] == normal
    assert fifo(6) in hub.values() and set(hub.values()) <= {fifo(6), normal}, hub
    if not permitted:
        assert "swarm-bridge rehearse: --rt-priority 5: not permitted" in err


@pytest.mark.timeout(240)
def test_a_stub_flight_runs_its_ground_sensors_and_agents_sched_fifo(tmp_path):
    """A whole flight (`rehearse` of tetra4 with `[mission] takeoff = true`, against the stub)
    at `--rt-priority 5`: `swarm-bridge sensors`, the flight's camera source, is SCHED_FIFO 5 in
    every thread and every agent 7; the flight itself runs as without it."""
    from importlib import resources

    permitted = _permitted()
    scenario = tmp_path / "tetra4-takeoff.toml"
    scenario.write_text(resources.files("controllers").joinpath("scenarios", "tetra4.toml").read_text()
                        + "\n[mission]\ntakeoff = true\n")
    proc = subprocess.Popen([sys.executable, "-m", "swarm_bridge.cli", "rehearse", str(scenario), "--airframe", "multirotor",
                             "--rt-priority", "5", "--duration", "5", "--json", "--quiet", "--no-record",
                             "--run-dir", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
                            env=dict(os.environ, PYTHONPATH=str(ROOT), HOME=str(tmp_path)), start_new_session=True)
    seen: dict[str, dict[str, int]] = {}
    try:
        deadline = time.monotonic() + 90
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
            kinds = {pid: ("agent" if " agent " in cmd else "sensors" if " sensors " in cmd else None)
                     for pid in _descendants(proc.pid) for cmd in [_cmdline(pid)]}
            if sorted(k for k in kinds.values() if k) == ["agent"] * 4 + ["sensors"]:
                time.sleep(1.0)  # past their start-up: the policy is set before their sessions open
                seen = {f"{k}{pid}": _policies(pid) for pid, k in kinds.items() if k}
                break
        out, err = communicate_and_stop(proc, timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert [sum(k.startswith(w) for k in seen) for w in ("agent", "sensors")] == [4, 1], (seen, err[-2000:])
    fifo = (lambda prio: (SCHED_FIFO, prio)) if permitted else (lambda prio: (SCHED_OTHER, 0))
    for kind, threads in seen.items():
        want = fifo(7) if kind.startswith("agent") else fifo(5)
        assert set(threads.values()) == {want}, (kind, threads)
    summary = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0 and summary["landed"] and summary["failsafe_events"] == 0, (summary, err[-2000:])
    if not permitted:  # said once, in the sensors' own log
        logs = "".join(f.read_text(errors="replace") for f in (tmp_path / "run").glob("*.log"))
        assert "swarm-bridge sensors: --rt-priority 5: not permitted" in logs
