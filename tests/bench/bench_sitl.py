"""SITL scale benchmark (issue 3): the largest number of vehicles one `swarm-sitl` process keeps
at real time with 50 Hz telemetry and 50 Hz setpoints per vehicle, and its CPU per vehicle.

For each size n: a generated n-vehicle scenario; `swarm-sitl --speedup 1` on free ports; a load
generator in its own process (raw UDP sockets, one per vehicle, epoll, setpoints pre-encoded
once) that sets ATTITUDE_QUATERNION and LOCAL_POSITION_NED to 50 Hz with SET_MESSAGE_INTERVAL,
arms, enters OFFBOARD, then streams SET_POSITION_TARGET_LOCAL_NED at 50 Hz to every vehicle
(deadline-paced, spread over 4 slots per period) while counting every telemetry frame it gets.

Measured over a steady window (after a warm-up), all in one run:
- clock lag = 1 - slope of (sim time in vehicle 0's LOCAL_POSITION_NED.time_boot_ms) against
  (wall arrival time), a least-squares fit over every such frame in the window; and the SITL's
  own `--stats` (max seconds behind its deadlines, overall lag).
- SITL CPU = d(utime + stime)/d(wall) from /proc/<pid>/stat, as a fraction of one core; per
  vehicle = that / n. The load generator's own CPU is printed beside it.
- telemetry frames received per vehicle per second, setpoints sent per vehicle per second,
  setpoints the SITL accepted (its stats).
A size passes when |lag| < 1 %, every vehicle acknowledged OFFBOARD and the SITL accepted >= 99 %
of the setpoints sent. `core/sim s` = SITL CPU seconds per sim second (= CPU fraction / (1 - lag): the cost of real time
even when a loaded machine starves the process); `veh/core` = n / that: the CPU-bound extrapolation, printed
beside the measured pass/fail, not instead of it (one process is capped at 254 vehicles by the
one-byte MAVLink system id).

    .venv/bin/python tests/bench/bench_sitl.py [--sizes 50,100,200,254] [--window 8] [--warmup 3]

The machine's load average is printed: the numbers are only meaningful relative to it.

Second case, `--zenoh` ("SITL with sensors publishing on a zenoh router", speedup 1): as a
rehearsal runs it (swarm_bridge/rehearsal.py sitl_argv): a generated lattice scenario
(bench_bridge.lattice_scenario: camera + range 30 Hz, 4 nearest neighbours both ways), a
router-mode zenoh session in this process (the hub) with one subscriber on `sb/<run>/**` that
counts what arrives, `swarm-sitl --zenoh-connect <hub> --clock-hz 50`, and the load generator
above sending #84 AND #82 (rigid-body agents) at 50 Hz per vehicle as separate datagrams (as
pymavlink's udpout does) while reading 50 Hz ATTITUDE_QUATERNION + LOCAL_POSITION_NED. Printed
side by side for the sizes: SITL CPU per vehicle (whole process and its main thread), lag vs real
time (telemetry slope and --stats), messages received at the hub per second by kind (the published
content), and for cameras: the put delay after its tick's real-time deadline (t_wall_pub - the
wall time the sample's delivery tick was due), the hop (subscriber arrival - t_wall_pub, through
the router) and their sum (due -> subscriber: what an agent waits), each p50/p99.

    .venv/bin/python tests/bench/bench_sitl.py --zenoh [--sizes 16,32,64] [--window 8] [--warmup 3]

Side by side, `--trees OLD NEW [--rounds 3]` (either case): each size is run with OLD's and NEW's
`swarm-sitl` (its tree first on sys.path), alternating, `--rounds` times, driven by the same load
generator (this file's); the table gives per tree the median SITL CPU seconds per sim second (whole
process and main thread) and NEW / OLD of the medians and of the best runs. OLD OLD measures the
noise band. `--ab REF` is `--trees <REF in a detached git worktree> <this tree>` (the worktree is
removed afterwards). Run it under /work/heavy.lock: the ratios only mean something from one run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: proc_stat

from proc_stat import CLK_TCK, cpu_ticks, process_cpu_s, stat_of  # noqa: E402

proc_cpu_s = process_cpu_s


def thread_cpu_s(pid: int, tid: int) -> float:
    """utime + stime of one thread (the main thread: tid = pid) in seconds."""
    return cpu_ticks(stat_of(f"/proc/{pid}/task/{tid}/stat")[1]) / CLK_TCK


def write_scenario(n: int, path: Path) -> None:
    side = math.ceil(math.sqrt(n))
    pos = [[3.0 * (i % side), 3.0 * (i // side), -10.0] for i in range(n)]
    edges = [[i, i + 1] for i in range(n - 1)]
    path.write_text(
        f'name = "bench{n}"\n[formation]\npositions = {json.dumps(pos)}\nbearing_edges = {json.dumps(edges)}\n'
        "[control]\nmax_speed = 5.0\nmax_rate = 2.0\n"
    )


# ----------------------------------------------------------------------------- load generator
def loadgen(base: int, n: int, rate: float, warmup: float, window: float, sitl_pid: int,
            attitude: bool = False) -> dict:
    """Drive n vehicles (see the module docstring); attitude=True also sends a #82 body-rate
    setpoint (type_mask 128, thrust 0.5: what a rigid-body agent sends) per #84, its own datagram."""
    os.environ["MAVLINK20"] = "1"
    from sitl.mav import Codec, mavlink  # setup encoding only; the hot path is pre-encoded bytes

    gcs = Codec(255, 190)
    sel = selectors.DefaultSelector()
    socks = []
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.connect(("127.0.0.1", base + i))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, i)
        socks.append(s)
    K = 8  # pre-encoded setpoint variants per vehicle: a slow circle
    setpoints = [[gcs.encode(mavlink.MAVLink_set_position_target_local_ned_message(
        0, i + 1, 1, 1, 3527, 0, 0, 0, 0.3 * math.cos(2 * math.pi * k / K), 0.3 * math.sin(2 * math.pi * k / K),
        0, 0, 0, 0, 0, 0)) for k in range(K)] for i in range(n)]
    att = [[gcs.encode(mavlink.MAVLink_set_attitude_target_message(
        0, i + 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.05 * math.cos(2 * math.pi * k / K), 0.5))
        for k in range(K)] for i in range(n)] if attitude else None

    def cmd(i, c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return gcs.encode(mavlink.MAVLink_command_long_message(i + 1, 1, c, 0, *p))

    for i, s in enumerate(socks):
        s.send(gcs.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
        s.send(cmd(i, 511, 31, 1e6 / rate))
        s.send(cmd(i, 511, 32, 1e6 / rate))
        s.send(cmd(i, 400, 1))
        s.send(setpoints[i][0])
    acks_ok = set()
    frames = [0] * n
    samples = []  # (wall arrival, sim s) of vehicle 0's LOCAL_POSITION_NED
    sent = 0
    period = 1.0 / rate
    slots = 4
    t0 = time.monotonic()
    t_mode = t0 + 0.3  # OFFBOARD once setpoints have streamed a little
    mode_sent = False
    w_start = t0 + warmup
    w_end = w_start + window
    marks = {}
    k = 0
    while True:
        deadline = t0 + k * period / slots
        now = time.monotonic()
        while now < deadline:
            for key, _ in sel.select(deadline - now):
                i = key.data
                s = key.fileobj
                while True:
                    try:
                        data = s.recv(65535)
                    except BlockingIOError:
                        break
                    t_rx = time.monotonic()
                    off, L = 0, len(data)
                    while off + 12 <= L and data[off] == 0xFD:
                        plen = data[off + 1]
                        msg_id = data[off + 7] | (data[off + 8] << 8) | (data[off + 9] << 16)
                        if msg_id == 32 and i == 0 and w_start <= t_rx <= w_end:
                            pl = data[off + 10: off + 10 + min(plen, 4)].ljust(4, b"\0")
                            samples.append((t_rx, int.from_bytes(pl, "little") / 1000.0))
                        elif msg_id == 77 and mode_sent:
                            pl = data[off + 10: off + 10 + plen].ljust(10, b"\0")
                            if pl[0] | (pl[1] << 8) == 176 and pl[2] == 0:
                                acks_ok.add(i)
                        frames[i] += 1
                        off += 12 + plen + (13 if data[off + 2] & 1 else 0)
            now = time.monotonic()
        if not mode_sent and now >= t_mode:
            for i, s in enumerate(socks):
                s.send(cmd(i, 176, 1, 6, 0))
            mode_sent = True
        slot = k % slots
        j = (k // slots) % K
        for i in range(slot, n, slots):
            try:
                socks[i].send(setpoints[i][j])
                sent += 1
                if att is not None:
                    socks[i].send(att[i][j])
                    sent += 1
            except BlockingIOError:
                pass
        k += 1
        if "start" not in marks and now >= w_start:
            main_start = thread_cpu_s(sitl_pid, sitl_pid)
            marks["start"] = (now, proc_cpu_s(sitl_pid), resource.getrusage(resource.RUSAGE_SELF), sum(frames), sent)
        if now >= w_end:
            marks["end"] = (now, proc_cpu_s(sitl_pid), resource.getrusage(resource.RUSAGE_SELF), sum(frames), sent)
            main_end = thread_cpu_s(sitl_pid, sitl_pid)
            break
    (ws, cs, rs, fs, ss), (we, ce, re_, fe, se) = marks["start"], marks["end"]
    wall = we - ws
    # least-squares slope of sim time vs wall time
    if len(samples) >= 10:
        mx = sum(a for a, _ in samples) / len(samples)
        my = sum(b for _, b in samples) / len(samples)
        sxx = sum((a - mx) ** 2 for a, _ in samples)
        sxy = sum((a - mx) * (b - my) for a, b in samples)
        slope = sxy / sxx
    else:
        slope = float("nan")
    own = (re_.ru_utime + re_.ru_stime) - (rs.ru_utime + rs.ru_stime)
    for s in socks:
        s.close()
    return {
        "n": n, "wall_s": wall, "lag": 1.0 - slope, "samples": len(samples),
        "sitl_cpu": (ce - cs) / wall, "sitl_main_cpu": (main_end - main_start) / wall, "loadgen_cpu": own / wall,
        "window_wall": [ws, we],
        "telemetry_per_vehicle_hz": (fe - fs) / wall / n, "setpoints_per_vehicle_hz": (se - ss) / wall / n,
        "setpoints_sent_total": sent, "offboard_acks": len(acks_ok),
    }


# ----------------------------------------------------------------------------- driver
def _results(lg, sp) -> tuple[dict, dict]:
    """(the load generator's JSON result, the SITL's last --stats line); RuntimeError if the
    load generator failed."""
    if lg.returncode != 0:
        raise RuntimeError(f"load generator failed: {lg.stderr}")
    stats = {}
    for line in sp.stderr_text.splitlines():
        if line.startswith("{"):
            stats = json.loads(line)
    return json.loads(lg.stdout.strip().splitlines()[-1]), stats


def _judged(res: dict, stats: dict, n: int) -> dict:
    """res with the SITL's own figures (its --stats line) and the verdict: real time (lag < 1 %),
    >= 99 % of the setpoints sent accepted, every vehicle in offboard."""
    res["sitl_max_behind_s"] = stats.get("max_behind_s", float("nan"))
    res["sitl_overall_lag"] = stats.get("lag", float("nan"))
    res["setpoints_accepted_total"] = stats.get("setpoints_accepted", 0)
    res["accepted_ratio"] = res["setpoints_accepted_total"] / max(1, res["setpoints_sent_total"])
    # CPU seconds per sim second: what real time costs, even when a loaded machine starves the SITL
    res["cpu_per_sim_s"] = res["sitl_cpu"] / max(1e-9, 1.0 - res["lag"])
    res["pass"] = abs(res["lag"]) < 0.01 and res["accepted_ratio"] >= 0.99 and res["offboard_acks"] == n
    return res


def _tree_kw(tree: str | None) -> dict:
    """SitlProcess keywords that run `tree`'s swarm-sitl (None: this tree's)."""
    if tree is None:
        return {}
    tree = os.path.abspath(tree)
    return {"cwd": tree, "env": dict(os.environ, PYTHONPATH=tree)}


def run_size(n: int, window: float, warmup: float, rate: float, tmp: Path, tree: str | None = None) -> dict:
    from sitl.testing import SitlProcess, free_udp_base

    scen = tmp / f"bench{n}.toml"
    write_scenario(n, scen)
    base = free_udp_base(n)
    with SitlProcess(str(scen), "--base-port", str(base), "--stats", "--max-speed", "5", **_tree_kw(tree)) as sp:
        lg = subprocess.run(
            [sys.executable, __file__, "--loadgen", "--base", str(base), "--n", str(n), "--rate", str(rate),
             "--warmup", str(warmup), "--window", str(window), "--sitl-pid", str(sp.proc.pid)],
            capture_output=True, text=True, timeout=warmup + window + 60)
        sp.stop(signal.SIGTERM)
    res, stats = _results(lg, sp)
    return _judged(res, stats, n)


# ----------------------------------------------------------------------------- zenoh case
class HubCounter:
    """The hub side of the zenoh case: a router session (the rehearsal's hub) and, in a client
    session connected to it (as the agents and the recorder are), one subscriber on sb/<run>/**:
    every message crosses the router as it does to an agent (SITL -> router -> client).

    Per message (in zenoh's receive thread; a few struct reads, no decode): arrival monotonic
    time and kind; for Camera also (t_sim, t_wall_pub, time.time() at arrival); for Clock
    (t_sim, t_wall). Counted over the load generator's window afterwards.
    """

    def __init__(self, run_id: str):
        from swarm_bridge.bus.session import free_tcp_endpoint, open_session

        self.endpoint = free_tcp_endpoint()
        self.session = open_session("router", listen=[self.endpoint])
        self.client = open_session("client", connect=[self.endpoint])
        self.arrivals: list[tuple[float, int]] = []  # (monotonic, msg_type)
        self.cameras: list[tuple[float, float, float]] = []  # (t_sim, t_wall_pub, t_wall_rx)
        self.clocks: list[tuple[float, float]] = []  # (t_sim, t_wall)
        self.sub = self.client.declare_subscriber(f"sb/{run_id}/**", self._on)

    def _on(self, sample) -> None:
        import struct as _st

        b = sample.payload.to_bytes()
        now, wall = time.monotonic(), time.time()
        t = b[3] if len(b) >= 8 else 0
        self.arrivals.append((now, t))
        if t == 2:  # Camera: header 8 bytes, then <HHQdd agent, k, seq, t_sim, t_wall_pub
            _, _, _, ts, tw = _st.unpack_from("<HHQdd", b, 8)
            self.cameras.append((ts, tw, wall))
        elif t == 1:  # Clock: <Qddd seq, t_sim, t_wall, speedup
            _, ts, tw, _ = _st.unpack_from("<Qddd", b, 8)
            self.clocks.append((ts, tw))

    def close(self) -> None:
        try:
            self.sub.undeclare()
            self.client.close()
        finally:
            self.session.close()


def _pct(x: list[float], q: float) -> float:
    if not x:
        return float("nan")
    x = sorted(x)
    return x[min(len(x) - 1, int(q * len(x)))]


def run_zenoh_size(n: int, window: float, warmup: float, rate: float, tmp: Path, clock_hz: float = 50.0,
                   sitl_args: tuple[str, ...] = (), tree: str | None = None) -> dict:
    """One size of the zenoh case (module docstring): SITL + sensors on a router, fake agents."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_bridge import lattice_scenario

    from controllers.scenario import load_scenario
    from sitl.testing import SitlProcess, free_udp_base

    scen = lattice_scenario(n, tmp / f"lattice{n}.toml", camera_hz=30.0, control_hz=rate)
    latency_s = float(load_scenario(str(scen)).sensors.latency_s)
    run_id = "benchz"
    hub = HubCounter(run_id)
    base = free_udp_base(n)
    try:
        with SitlProcess(str(scen), "--base-port", str(base), "--stats", "--zenoh-connect", hub.endpoint,
                         "--run-id", run_id, "--clock-hz", repr(clock_hz), "--seed", "0", *sitl_args,
                         **_tree_kw(tree)) as sp:
            lg = subprocess.run(
                [sys.executable, __file__, "--loadgen", "--attitude", "--base", str(base), "--n", str(n),
                 "--rate", str(rate), "--warmup", str(warmup), "--window", str(window),
                 "--sitl-pid", str(sp.proc.pid)],
                capture_output=True, text=True, timeout=warmup + window + 60)
            sp.stop(signal.SIGTERM)
    finally:
        hub.close()
    res, stats = _results(lg, sp)
    ws, we = res["window_wall"]
    kinds = {1: "clock", 2: "camera", 3: "range"}
    counts = {v: 0 for v in kinds.values()}
    for t, k in hub.arrivals:
        if ws <= t <= we and k in kinds:
            counts[kinds[k]] += 1
    res["hub_hz"] = {k: c / (we - ws) for k, c in counts.items()}
    # the sim clock's wall anchor: the earliest clock (t_wall - t_sim) = a tick that ran on its deadline
    anchor = min(tw - ts for ts, tw in hub.clocks) if hub.clocks else float("nan")
    t_lo = hub.clocks[len(hub.clocks) // 4][0] if hub.clocks else 0.0  # skip the start-up quarter
    put_delay = [tw - (ts + latency_s + anchor) for ts, tw, _ in hub.cameras if ts >= t_lo]
    hop = [rx - tw for ts, tw, rx in hub.cameras if ts >= t_lo]
    arrive = [rx - (ts + latency_s + anchor) for ts, tw, rx in hub.cameras if ts >= t_lo]
    res["camera_put_delay_ms"] = (1e3 * _pct(put_delay, 0.5), 1e3 * _pct(put_delay, 0.99))
    res["camera_arrival_ms"] = (1e3 * _pct(arrive, 0.5), 1e3 * _pct(arrive, 0.99))
    res["camera_hop_ms"] = (1e3 * _pct(hop, 0.5), 1e3 * _pct(hop, 0.99))
    return _judged(res, stats, n)


def main_trees(a) -> int:
    """--trees OLD NEW: both trees' SITL per size, alternating, `a.rounds` times (module docstring)."""
    import statistics

    sizes = [int(x) for x in a.sizes.split(",")]
    case = "zenoh (sensors on a router)" if a.zenoh else "MAVLink only"
    print(f"# swarm-sitl side by side, {case}: OLD {a.ab or a.trees[0]}  NEW {a.trees[1]}; {a.rate:g} Hz setpoints and "
          f"telemetry per vehicle; window {a.window:g} s after {a.warmup:g} s; {a.rounds} alternating rounds; "
          f"loadavg at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print("# CPU = SITL CPU seconds per sim second (whole process / main thread), median of the rounds")
    print(f"{'n':>4} {'old CPU':>8} {'new CPU':>8} {'new/old':>7} {'best n/o':>8} {'old main':>8} {'new main':>8} "
          f"{'new/old':>7} {'old lag %':>9} {'new lag %':>9}  pass old/new")
    results = []
    with tempfile.TemporaryDirectory() as td:
        for n in sizes:
            runs: list[list[dict]] = [[], []]
            for r in range(a.rounds):
                for j in ((0, 1) if r % 2 == 0 else (1, 0)):
                    if a.zenoh:
                        res = run_zenoh_size(n, a.window, a.warmup, a.rate, Path(td), a.clock_hz, tuple(a.sitl_arg),
                                             tree=a.trees[j])
                    else:
                        res = run_size(n, a.window, a.warmup, a.rate, Path(td), tree=a.trees[j])
                    runs[j].append(res)

            def med(j, key):
                return statistics.median(r[key] for r in runs[j])

            def main_per_sim(r):
                return r["sitl_main_cpu"] / max(1e-9, 1.0 - r["lag"])

            cpu = [med(j, "cpu_per_sim_s") for j in (0, 1)]
            best = [min(r["cpu_per_sim_s"] for r in runs[j]) for j in (0, 1)]
            main = [statistics.median(main_per_sim(r) for r in runs[j]) for j in (0, 1)]
            lag = [med(j, "lag") for j in (0, 1)]
            ok = ["".join("y" if r["pass"] else "n" for r in runs[j]) for j in (0, 1)]
            print(f"{n:>4} {cpu[0]:>8.3f} {cpu[1]:>8.3f} {cpu[1] / cpu[0]:>7.3f} {best[1] / best[0]:>8.3f} "
                  f"{main[0]:>8.3f} {main[1]:>8.3f} {main[1] / main[0]:>7.3f} {100 * lag[0]:>9.3f} {100 * lag[1]:>9.3f}  "
                  f"{ok[0]}/{ok[1]}", flush=True)
            results.append({"n": n, "old": runs[0], "new": runs[1]})
    print(f"# loadavg at end {os.getloadavg()[0]:.2f}")
    if a.json:
        print(json.dumps(results))
    return 0


def main_zenoh(a) -> int:
    sizes = [int(x) for x in a.sizes.split(",")]
    print(f"# SITL with sensors publishing on a zenoh router, speedup 1: lattice scenarios, camera + range 30 Hz, "
          f"clock {a.clock_hz:g} Hz, #84 + #82 setpoints and ATTITUDE_QUATERNION + LOCAL_POSITION_NED at {a.rate:g} Hz "
          f"per vehicle; window {a.window:g} s after {a.warmup:g} s warm-up; loadavg at start "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    hdr = (f"{'n':>4} {'core/veh':>8} {'main/veh':>8} {'sitl cores':>10} {'lag %':>7} {'stats lag %':>11} "
           f"{'behind ms':>9} {'cam Hz/veh':>10} {'rng Hz/veh':>10} {'clock Hz':>8} {'put ms p50/p99':>14} "
           f"{'hop ms p50/p99':>14} {'due->sub p50/p99':>16} {'accepted':>8} {'loadgen':>7}  pass")
    print(hdr)
    results = []
    with tempfile.TemporaryDirectory() as td:
        for n in sizes:
            r = run_zenoh_size(n, a.window, a.warmup, a.rate, Path(td), a.clock_hz, tuple(a.sitl_arg))
            results.append(r)
            h = r["hub_hz"]
            pd, hp, ar = r["camera_put_delay_ms"], r["camera_hop_ms"], r["camera_arrival_ms"]
            print(f"{n:>4} {r['sitl_cpu'] / n:>8.4f} {r['sitl_main_cpu'] / n:>8.4f} {r['sitl_cpu']:>10.3f} "
                  f"{100 * r['lag']:>7.3f} {100 * r['sitl_overall_lag']:>11.3f} {1000 * r['sitl_max_behind_s']:>9.1f} "
                  f"{h['camera'] / n:>10.2f} {h['range'] / n:>10.2f} {h['clock']:>8.2f} "
                  f"{pd[0]:>6.2f}/{pd[1]:<7.2f} {hp[0]:>6.2f}/{hp[1]:<7.2f} {ar[0]:>7.2f}/{ar[1]:<8.2f} "
                  f"{100 * r['accepted_ratio']:>7.1f}% "
                  f"{r['loadgen_cpu']:>7.3f}  {'yes' if r['pass'] else 'NO'}", flush=True)
    print(f"# loadavg at end {os.getloadavg()[0]:.2f}")
    if a.json:
        print(json.dumps(results))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default=None, help="default 50,100,200,254 (--zenoh: 16,32,64)")
    ap.add_argument("--window", type=float, default=8.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--keep-going", action="store_true", help="run every size even after one fails")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--zenoh", action="store_true",
                    help="the case 'SITL with sensors publishing on a zenoh router' (default sizes 16,32,64)")
    ap.add_argument("--clock-hz", type=float, default=50.0, help="--zenoh: swarm-sitl --clock-hz (rehearsal: 50)")
    ap.add_argument("--sitl-arg", action="append", default=[],
                    help="--zenoh: extra swarm-sitl argument (repeatable), e.g. --sitl-arg=--no-sensor-batching")
    ap.add_argument("--trees", nargs=2, metavar=("OLD", "NEW"), help="two source trees' SITL side by side")
    ap.add_argument("--ab", metavar="REF", help="--trees with the code at git REF (a temporary worktree) as OLD, this tree as NEW")
    ap.add_argument("--rounds", type=int, default=3, help="--trees: alternating rounds per size")
    ap.add_argument("--loadgen", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--attitude", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--base", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--sitl-pid", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.loadgen:
        print(json.dumps(loadgen(a.base, a.n, a.rate, a.warmup, a.window, a.sitl_pid, a.attitude)), flush=True)
        return 0
    if a.ab:
        from ref_tree import ref_worktree

        with ref_worktree(a.ab) as old:
            a.trees = [str(old), str(ROOT)]
            a.sizes = a.sizes or ("32" if a.zenoh else "100,200")
            return main_trees(a)
    if a.trees:
        a.sizes = a.sizes or ("32" if a.zenoh else "100,200")
        return main_trees(a)
    if a.zenoh:
        a.sizes = a.sizes or "16,32,64"
        return main_zenoh(a)
    a.sizes = a.sizes or "50,100,200,254"
    sizes = [int(x) for x in a.sizes.split(",")]
    print(f"# swarm-sitl scale benchmark: {a.rate:g} Hz telemetry (ATTITUDE_QUATERNION + LOCAL_POSITION_NED) and "
          f"{a.rate:g} Hz setpoints per vehicle; window {a.window:g} s after {a.warmup:g} s warm-up; "
          f"loadavg at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    hdr = (f"{'n':>5} {'lag %':>7} {'behind ms':>9} {'sitl CPU %':>10} {'CPU/veh %':>9} {'tlm Hz/veh':>10} "
           f"{'sp Hz/veh':>9} {'accepted':>8} {'loadgen %':>9} {'core/sim s':>10} {'veh/core':>8}  pass")
    print(hdr)
    results = []
    best = 0
    with tempfile.TemporaryDirectory() as td:
        for n in sizes:
            r = run_size(n, a.window, a.warmup, a.rate, Path(td))
            results.append(r)
            print(f"{n:>5} {100 * r['lag']:>7.3f} {1000 * r['sitl_max_behind_s']:>9.1f} {100 * r['sitl_cpu']:>10.1f} "
                  f"{100 * r['sitl_cpu'] / n:>9.3f} {r['telemetry_per_vehicle_hz']:>10.1f} {r['setpoints_per_vehicle_hz']:>9.1f} "
                  f"{100 * r['accepted_ratio']:>7.1f}% {100 * r['loadgen_cpu']:>9.1f} {r['cpu_per_sim_s']:>10.3f} {n / max(r['cpu_per_sim_s'], 1e-9):>8.0f}  "
                  f"{'yes' if r['pass'] else 'NO'}", flush=True)
            if r["pass"]:
                best = max(best, n)
            elif not a.keep_going:
                break
    print(f"# largest real-time size: {best} vehicles (target >= 200 within one core); "
          f"loadavg at end {os.getloadavg()[0]:.2f}")
    if a.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
