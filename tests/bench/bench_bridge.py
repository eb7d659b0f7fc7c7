"""Bridge benchmarks (issue 4), printed side by side with their targets, measured in one run.

1. Latency, measurement published -> setpoint on the MAVLink wire: 8 agents at 50 Hz (the camera
   at 50 Hz, so every control tick is triggered by a fresh measurement). A UDP tap sits between
   each agent and its SITL vehicle; the kernel stamps every SET_POSITION_TARGET_LOCAL_NED (#84)
   datagram as it arrives at the tap's socket (SO_TIMESTAMPNS); latency = that arrival time -
   t_wall_pub of the newest Camera message of that agent published before it (the SITL stamps t_wall_pub when it publishes). The agents' own
   State.loop_latency (send time - t_wall_pub of the camera message used) is printed beside it.
   Target: p99 < 5 ms.
2. Largest real-time swarm: rehearsals at speedup 1 with n = 8, 16, 24, 32, ... vehicles (a
   generated lattice formation, camera 30 Hz, control 50 Hz); each agent's setpoint rate is
   d(setpoints_sent)/d(wall time) over a steady window from its State messages. A size passes
   when every agent holds 50 Hz within 5 %. Target: >= 32 vehicles.
3. The recorder keeps up (issue 5): at each size, the recorder's received vs logged counts.
4. `swarm-bridge rehearse cube8 --speedup 5` wall time (target <= 30 s, converged), with PX4 and
   with ArduPilot, as the CLI runs it (processes, recorder on).

    .venv/bin/python tests/bench/bench_bridge.py [--sizes 8,16,24,32,40] [--window 8] [--no-record]

Run on a quiet machine: the numbers are only meaningful relative to the load at the time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import selectors
import socket
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from swarm_bridge import procs
from swarm_bridge.bus import keys
from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig, dump_toml

MSG_SET_POSITION_TARGET_LOCAL_NED = 84
MSG_SET_ATTITUDE_TARGET = 82


def lattice_graph(n: int, k: int = 4) -> tuple[np.ndarray, set[tuple[int, int]]]:
    """n NED positions on a 2.5 m lattice (z up to 3 layers, 10 m up) and the edges (i, j) of
    each agent's k nearest neighbours, both directions."""
    nx = int(math.ceil(n ** (1 / 3)))
    pts = [(2.5 * a, 2.5 * b, -10.0 - 2.5 * c) for c in range(nx) for b in range(nx) for a in range(nx)][:n]
    P = np.array(pts)
    d = np.linalg.norm(P[:, None] - P[None], axis=2) + np.eye(n) * 1e9
    edges = set()
    for i in range(n):
        for j in np.argsort(d[i])[:k]:
            edges.add((i, int(j)))
            edges.add((int(j), i))
    return P, edges


def lattice_scenario(n: int, path: Path, camera_hz: float = 30.0, control_hz: float = 50.0,
                     duration: float = 30.0, k: int = 4, stagger: bool = True) -> Path:
    """A TOML scenario: n agents on a 2.5 m lattice (z up to 3 layers), each observing its k
    nearest neighbours (both directions), bearing_only law, small perturbation."""
    P, edges = lattice_graph(n, k)
    doc = {
        "name": f"lattice{n}",
        "description": f"bench: {n} agents on a lattice, {k} nearest neighbours",
        "formation": {"positions": [list(map(float, p)) for p in P],
                      "bearing_edges": [list(e) for e in sorted(edges)]},
        "initial": {"seed": 1, "position_noise": 0.2, "attitude_noise_deg": 5.0, "scale": 1.05},
        "control": {"law": "bearing_only", "max_speed": 1.0, "max_rate": 0.5, "rate_hz": control_hz},
        "sensors": {"rate_hz": camera_hz, "max_range_m": 100.0, "stagger": stagger},
        "safety": {"min_separation_m": 0.3},
        "sim": {"duration": duration},
    }
    path.write_text(dump_toml(doc))
    return path


class MavlinkTap(threading.Thread):
    """UDP relay agent <-> SITL vehicle for n vehicles, stamping agent -> vehicle setpoints.

    Agent i sends to 127.0.0.1:listen_base+i; the tap forwards from its own socket to the vehicle
    at 127.0.0.1:vehicle_base+i and relays the vehicle's replies back to the agent's address.
    `arrivals[i]` collects the wall time of every #84 datagram from agent i as the kernel stamped
    it on arrival at the tap's socket (SO_TIMESTAMPNS: when the agent's send put it there, not
    when this process got a core to read it).
    """

    SO_TIMESTAMPNS = 35  # Linux <asm-generic/socket.h>; the control message type is the same number
    _CMSG = socket.CMSG_SPACE(16)  # struct timespec

    def __init__(self, n: int, listen_base: int, vehicle_base: int):
        super().__init__(daemon=True)
        self.n = n
        self.sel = selectors.DefaultSelector()
        self.arrivals: list[list[float]] = [[] for _ in range(n)]
        self.agent_addr: list[tuple | None] = [None] * n
        self.down: list[socket.socket] = []
        self.up: list[socket.socket] = []
        self.vehicle = [("127.0.0.1", vehicle_base + i) for i in range(n)]
        for i in range(n):
            d = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            d.bind(("127.0.0.1", listen_base + i))
            u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            u.bind(("127.0.0.1", 0))
            d.setsockopt(socket.SOL_SOCKET, self.SO_TIMESTAMPNS, 1)
            for s in (d, u):
                s.setblocking(False)
            self.sel.register(d, selectors.EVENT_READ, ("down", i))
            self.sel.register(u, selectors.EVENT_READ, ("up", i))
            self.down.append(d)
            self.up.append(u)
        self._halt = threading.Event()

    @staticmethod
    def _msgid(data: bytes) -> int:
        if len(data) >= 10 and data[0] == 0xFD:
            return data[7] | (data[8] << 8) | (data[9] << 16)
        if len(data) >= 6 and data[0] == 0xFE:
            return data[5]
        return -1

    def _kernel_time(self, anc) -> float:
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == self.SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = struct.unpack_from("qq", data)
                return sec + nsec * 1e-9
        return time.time()

    def run(self) -> None:
        while not self._halt.is_set():
            for key, _ in self.sel.select(timeout=0.1):
                kind, i = key.data
                sock = key.fileobj
                while True:
                    try:
                        data, anc, _, addr = sock.recvmsg(65536, self._CMSG)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    if kind == "down":
                        t = self._kernel_time(anc)
                        self.agent_addr[i] = addr
                        if self._msgid(data) == MSG_SET_POSITION_TARGET_LOCAL_NED:
                            self.arrivals[i].append(t)
                        self.up[i].sendto(data, self.vehicle[i])
                    elif self.agent_addr[i] is not None:
                        self.down[i].sendto(data, self.agent_addr[i])

    def close(self) -> None:
        self._halt.set()
        self.join(timeout=2)
        for s in self.down + self.up:
            s.close()


def tap_main(n: int, listen_base: int, vehicle_base: int, out_path: str) -> int:
    """Run a MavlinkTap in its own process (no GIL shared with the hub) until SIGINT/SIGTERM;
    then write the #84 arrival times to out_path (JSON list of lists)."""
    import signal

    tap = MavlinkTap(n, listen_base, vehicle_base)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    tap.start()
    print("tap: ready", flush=True)
    while not stop.is_set():
        stop.wait(0.2)
    tap.close()
    Path(out_path).write_text(json.dumps(tap.arrivals))
    return 0


class TappedRehearsal(Rehearsal):
    """A rehearsal whose agents talk MAVLink through a MavlinkTap."""

    tap_base: int = 0

    def mavlink_url(self, i: int) -> str:
        return f"udpout:127.0.0.1:{self.tap_base + i}"


def _percentiles_ms(x) -> tuple[float, float]:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan
    return float(np.percentile(x, 50) * 1e3), float(np.percentile(x, 99) * 1e3)


def bench_latency(tmp: Path, n: int = 8, seconds: float = 15.0, record: bool = False, stagger: bool = True,
                  overrides: dict | None = None, raw: dict | None = None) -> dict:
    """`raw` (a dict): also filled with the per-message data the figures come from: "hub"
    [(agent, seq, t_wall_pub, t seen at the hub)], "arrivals" (per agent, #84 at the tap),
    "t_from"/"t_to" (the window)."""
    scn = lattice_scenario(n, tmp / f"lat{n}-{stagger}.toml", camera_hz=50.0, control_hz=50.0, duration=seconds,
                           stagger=stagger)
    cfg = RehearsalConfig(scenario=str(scn), speedup=1.0, duration=seconds, record=record,
                          run_dir=str(tmp / f"lat{n}"), rrd=str(tmp / f"lat{n}.rrd"), keep_state_log=True,
                          **(overrides or {}))
    rh = TappedRehearsal(cfg)
    cam_pub: list[list[float]] = [[] for _ in range(n)]
    hub_delay: list[float] = []  # camera publish (SITL) -> seen at the hub's subscriber
    hub_seen: list[tuple] = []
    lat_agent: list[float] = []
    arrivals_path = tmp / f"lat{n}-arrivals.json"
    try:
        rh.start_world()
        rh.tap_base = procs.free_udp_block(n)
        boot = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_bridge; "
                f"sys.exit(bench_bridge.tap_main({n}, {rh.tap_base}, {rh.base_port}, {str(arrivals_path)!r}))")
        rh.sup.start("tap", [sys.executable, "-c", boot], ready="tap: ready", ready_timeout=30)
        body = struct.Struct("<HHQdd")

        def on_cam(sample):  # header 8 bytes, then u16 agent, u16 count, u64 seq, f64 t_sim, f64 t_wall_pub
            b = sample.payload.to_bytes()
            try:
                agent, _, seq, _, t_pub = body.unpack_from(b, 8)
                t = time.time()
                cam_pub[agent].append(t_pub)
                hub_delay.append(t - t_pub)
                hub_seen.append((agent, seq, t_pub, t))
            except (struct.error, IndexError):
                pass

        sub = rh.hub.declare_subscriber(keys.all_agents(rh.run_id, "camera"), on_cam)
        rh.start_agents()
        rh.wait_until(lambda: rh.t_first_row is not None, timeout=60)
        t_from = time.time() + 2.0  # skip the first seconds of the control loop
        rh.wait_until(lambda: False, timeout=seconds + 2.0)
        t_to = time.time()
        sub.undeclare()
    finally:
        rh.stop()  # the tap is a child too: stopped (SIGINT) with the others, writes its file
    summ = rh.summary()
    arrivals = json.loads(arrivals_path.read_text())
    if raw is not None:
        raw.update(hub=hub_seen, arrivals=arrivals, t_from=t_from, t_to=t_to)
    wire = []
    wire_by_agent = []
    for i in range(n):
        pubs = np.sort(np.asarray(cam_pub[i]))
        arr = np.asarray(arrivals[i])
        arr = arr[(arr >= t_from) & (arr <= t_to)]
        k = np.searchsorted(pubs, arr, side="right") - 1
        ok = k >= 0
        d = (arr[ok] - pubs[k[ok]]).tolist()
        wire.extend(d)
        wire_by_agent.append(_percentiles_ms(d)[0])
    for st in rh.all_states:
        if t_from <= st[0] <= t_to:
            lat_agent.append(st[1])
    p50, p99 = _percentiles_ms(wire)
    a50, a99 = _percentiles_ms(lat_agent)
    h50, h99 = _percentiles_ms(hub_delay[len(hub_delay) // 4:])
    rate = len([x for i in range(n) for x in arrivals[i] if t_from <= x <= t_to]) / max(t_to - t_from, 1e-9) / n
    return {"n": n, "wire_p50_ms": p50, "wire_p99_ms": p99, "agent_p50_ms": a50, "agent_p99_ms": a99,
            "bus_p50_ms": h50, "bus_p99_ms": h99, "loadavg": _loadavg(), "wire_p50_by_agent_ms": wire_by_agent,
            "setpoint_rate_hz": rate, "samples": len(wire),
            **{k: summ.get(k) for k in ("latency_steady_p50_ms", "latency_steady_p99_ms", "latency_startup_p50_ms",
                                        "latency_startup_p99_ms", "failsafe_events", "recorder_lost",
                                        "recorder_received")}}


ZENOH_POOLS = ("rx", "tx", "app", "acc", "net")  # zenoh's runtime threads are named <pool>-<k>


def _role_of(child_name: str) -> str:
    return "agents" if child_name.startswith(("agent", "host")) else child_name


def _roles_snap(rh) -> dict[str, dict]:
    """Per-thread CPU ticks of every process of the rehearsal, by role (bench_hub.snap)."""
    from bench_hub import snap

    out = {"rehearse": {str(os.getpid()): snap(os.getpid())}}
    for c in rh.sup.children:
        if c.running:
            out.setdefault(_role_of(c.name), {})[str(c.pid)] = snap(c.pid)
    return out


def _roles_cores(a: dict, b: dict, secs: float, sitl_stats: dict | None = None) -> dict[str, float]:
    """Cores per process kind between two `_roles_snap`s.

    hub = the zenoh threads of the rehearse process, monitor = its Python threads; sensors = the
    SITL's zenoh threads (they only publish the sensors and the clock) plus the share of its main
    thread spent in the world's tick hooks (the sensor model and the puts; from the SITL's
    --stats over the whole run); sitl = the rest of the SITL (physics, MAVLink)."""
    hz = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    sitl_main = 0.0
    for role, procs_ in b.items():
        for pid, threads in procs_.items():
            before = a.get(role, {}).get(pid, {})
            for tid, (name, t) in threads.items():
                v = (t - before.get(tid, (name, 0))[1]) / hz / secs
                zenoh = name.split("-")[0] in ZENOH_POOLS and name.split("-")[-1].isdigit()
                if role == "rehearse":
                    kind = "hub" if zenoh else "monitor"
                elif role == "sitl":
                    kind = "sensors" if zenoh else "sitl"
                    if tid == pid:
                        sitl_main += v
                else:
                    kind = role
                out[kind] = out.get(kind, 0.0) + v
    if sitl_stats and sitl_stats.get("main_cpu_s"):
        moved = sitl_main * min(1.0, sitl_stats.get("hooks_cpu_s", 0.0) / sitl_stats["main_cpu_s"])
        out["sitl"] = out.get("sitl", 0.0) - moved
        out["sensors"] = out.get("sensors", 0.0) + moved
    return out


def _loadavg() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def bench_swarm(tmp: Path, n: int, window: float = 8.0, record: bool = True, overrides: dict | None = None) -> dict:
    scn = lattice_scenario(n, tmp / f"sw{n}.toml", camera_hz=30.0, control_hz=50.0, duration=window + 10)
    cfg = RehearsalConfig(scenario=str(scn), speedup=1.0, duration=window + 4.0, record=record,
                          run_dir=str(tmp / f"sw{n}"), rrd=str(tmp / f"sw{n}.rrd"), ready_timeout=120.0,
                          keep_state_log=True, **(overrides or {}))
    rh = Rehearsal(cfg)
    per_agent: dict[int, list[tuple[float, int]]] = {i: [] for i in range(n)}
    ok_start = False
    try:
        rh.start()
        ok_start = rh.wait_until(lambda: rh.t_first_row is not None, timeout=60)
        rh.wait_until(lambda: False, timeout=2.0)  # settle
        t0 = time.time()
        cpu0 = _roles_snap(rh)
        load0 = _loadavg()
        rh.wait_until(lambda: False, timeout=window)
        t1 = time.time()
        cpu1 = _roles_snap(rh)
        load1 = _loadavg()
    finally:
        rh.stop()
    for wall, agent, sent, t_sim in rh.state_log:
        per_agent[agent].append((wall, sent, t_sim))
    rates, sim_rates, sim_speed = [], [], []
    for i in range(n):
        xs = [x for x in per_agent[i] if t0 <= x[0] <= t1]
        if len(xs) < 2:
            rates.append(0.0)
            sim_rates.append(0.0)
            continue
        rates.append((xs[-1][1] - xs[0][1]) / (xs[-1][0] - xs[0][0]))  # setpoints per wall second
        sim_rates.append((xs[-1][1] - xs[0][1]) / max(xs[-1][2] - xs[0][2], 1e-9))  # per sim second
        sim_speed.append((xs[-1][2] - xs[0][2]) / (xs[-1][0] - xs[0][0]))
    rates = np.asarray(rates)
    summ = rh.summary()
    cores = _roles_cores(cpu0, cpu1, t1 - t0, rh.sitl_stats())
    return {"n": n, "cores": cores, "loadavg": (load0, load1), "started": ok_start, "rate_min_hz": float(rates.min()), "rate_median_hz": float(np.median(rates)),
            "rate_max_hz": float(rates.max()), "sim_rate_min_hz": float(np.min(sim_rates)),
            "sim_rate_median_hz": float(np.median(sim_rates)),
            "sim_per_wall": float(np.median(sim_speed)) if sim_speed else math.nan, "holds_50hz": bool(np.all(np.abs(rates - 50.0) <= 2.5)),
            "latency_p99_ms": summ.get("latency_p99_ms"), "latency_steady_p99_ms": summ.get("latency_steady_p99_ms"),
            "failsafe_events": summ.get("failsafe_events"), "recorder_lost": summ.get("recorder_lost"),
            "recorder_received": summ.get("recorder_received"), "recorder_logged": summ.get("recorder_logged")}


def bench_speedup(tmp: Path, speedup: float = 5.0, autopilot: str = "px4", duration: float | None = None) -> dict:
    """`swarm-bridge rehearse cube8 --speedup X --json` as a process; wall time measured outside."""
    import subprocess

    args = [sys.executable, "-c", "import sys; from swarm_bridge.cli import main; sys.exit(main(sys.argv[1:]))",
            "rehearse", "cube8", "--speedup", str(speedup), "--autopilot", autopilot, "--json", "--quiet",
            "--rrd", str(tmp / f"speedup-{autopilot}.rrd"), "--run-dir", str(tmp / f"speedup-{autopilot}")]
    if duration is not None:
        args += ["--duration", str(duration)]
    t0 = time.monotonic()
    p = subprocess.run(args, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    try:
        s = json.loads(p.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        s = {"error": p.stderr[-500:]}
    sitl_stats = {}
    try:
        for line in (tmp / f"speedup-{autopilot}" / "sitl.log").read_text().splitlines():
            if line.startswith("{") and '"lag"' in line:
                sitl_stats = json.loads(line)
    except (OSError, ValueError):
        pass
    return {"autopilot": autopilot, "speedup": speedup, "wall_s": wall, "exit": p.returncode,
            "converged": s.get("converged"), "time_to_converge": s.get("time_to_converge"),
            "t_control_start": s.get("t_control_start"), "bearing_error": s.get("bearing_error"),
            "failsafe_events": s.get("failsafe_events"), "error": s.get("error"),
            "sitl_sim_s": sitl_stats.get("sim_s"), "sitl_wall_s": sitl_stats.get("wall_s"),
            "effective_speedup": (sitl_stats["sim_s"] / sitl_stats["wall_s"]) if sitl_stats.get("wall_s") else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="8,16,24,32,40")
    ap.add_argument("--window", type=float, default=8.0)
    ap.add_argument("--latency-seconds", type=float, default=15.0)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--skip-swarm", action="store_true")
    ap.add_argument("--skip-speedup", action="store_true")
    ap.add_argument("--speedup", type=float, default=5.0)
    args = ap.parse_args(argv)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    tmp = Path(tempfile.mkdtemp(prefix="bench-bridge-"))
    results = {}
    if not args.skip_latency:
        results["latency"] = []
        for stagger in (True, False):
            r = bench_latency(tmp, 8, args.latency_seconds, stagger=stagger)
            r["stagger"] = stagger
            results["latency"].append(r)
            what = ("free-running cameras (the default, [sensors] stagger = true: shutters spread over a period)" if stagger else
                    "synchronized shutters ([sensors] stagger = false: all 8 agents tick at once on 2 cores)")
            print(f"latency, {what}: 8 agents, 50 Hz camera+control, {r['samples']} setpoints at "
                  f"{r['setpoint_rate_hz']:.1f} Hz/agent")
            print(f"  measurement published -> #84 on the wire  p50 {r['wire_p50_ms']:.2f} ms  p99 {r['wire_p99_ms']:.2f} ms"
                  f"   target p99 < 5 ms   ratio p99/target {r['wire_p99_ms'] / 5.0:.2f}")
            print(f"  agent-reported loop latency              p50 {r['agent_p50_ms']:.2f} ms  p99 {r['agent_p99_ms']:.2f} ms")
            print(f"  of which camera publish -> hub (one zenoh hop, the agent's is one more)  p50 {r['bus_p50_ms']:.2f} ms  "
                  f"p99 {r['bus_p99_ms']:.2f} ms   (load average {r['loadavg']:.1f})")
            print("  wire p50 by agent id (ms): " + " ".join(f"{x:.2f}" for x in r["wire_p50_by_agent_ms"]), flush=True)
    if not args.skip_speedup:
        rows = []
        for ap_name in ("px4", "ardupilot"):
            r = bench_speedup(tmp, args.speedup, ap_name)
            rows.append(r)
            eff = f"{r['effective_speedup']:.2f}" if r["effective_speedup"] else "-"
            print(f"cube8 --speedup {args.speedup:g} --autopilot {ap_name}: wall {r['wall_s']:.1f} s (target <= 30 s, "
                  f"ratio {r['wall_s'] / 30:.2f}); converged {r['converged']} (t {r['time_to_converge']} s, "
                  f"control from {r['t_control_start']} s); effective speedup {eff}; failsafes {r['failsafe_events']}"
                  + (f"; error {r['error']}" if r["error"] else ""), flush=True)
        results["speedup"] = rows
    if not args.skip_swarm:
        best = 0
        rows = []
        for n in [int(x) for x in args.sizes.split(",")]:
            r = bench_swarm(tmp, n, args.window, record=not args.no_record)
            rows.append(r)
            print(f"swarm n={n:3d}: setpoint rate min {r['rate_min_hz']:.2f} median {r['rate_median_hz']:.2f} "
                  f"max {r['rate_max_hz']:.2f} Hz (per sim s: min {r['sim_rate_min_hz']:.2f} median "
                  f"{r['sim_rate_median_hz']:.2f}; sim/wall {r['sim_per_wall']:.3f}) -> "
                  f"{'holds' if r['holds_50hz'] else 'FAILS'} 50 Hz +-5 %; "
                  f"loop latency p99 {r['latency_p99_ms']} ms; recorder received {r['recorder_received']} "
                  f"logged {r['recorder_logged']}", flush=True)
            c = r["cores"]
            print(f"    CPU cores during the window: agents {c['agents']:.2f} ({c['agents'] / n:.3f} per agent), "
                  f"sitl {c['sitl']:.2f}, sensors {c.get('sensors', 0):.2f}, recorder {c.get('recorder', 0):.2f}, "
                  f"hub {c['hub']:.2f}, monitor {c.get('monitor', 0):.2f}; "
                  f"load average {r['loadavg'][0]:.1f} -> {r['loadavg'][1]:.1f}", flush=True)
            if r["holds_50hz"]:
                best = n
            else:
                break
        results["swarm"] = rows
        print(f"largest real-time swarm holding 50 Hz within 5 %: {best} vehicles   target >= 32   "
              f"ratio {best / 32:.2f}")
        # capacity on 2 otherwise idle cores from the per-role cost measured at the largest passing size
        ref = next((r for r in reversed(rows) if r["holds_50hz"]), rows[0])
        c = ref["cores"]
        per_agent = c["agents"] / ref["n"]
        fixed_per_agent = sum(c.get(k, 0.0) for k in ("sitl", "sensors", "recorder", "hub", "monitor")) / ref["n"]  # these scale with n too
        ncpu = os.cpu_count() or 2
        print(f"CPU model from n={ref['n']}: {per_agent:.3f} core per agent + {fixed_per_agent:.3f} per vehicle in "
              f"sitl/recorder/hub -> at most ~{ncpu / (per_agent + fixed_per_agent):.0f} vehicles on {ncpu} idle cores")
        # everything is paced in sim time, so CPU scales with the speedup
        need8 = 8 * (per_agent + fixed_per_agent)
        print(f"  cube8-sized run: {need8:.2f} cores at speedup 1 -> speedup 5 needs ~{5 * need8:.1f} cores "
              f"(max sustainable speedup on {ncpu} idle cores ~{ncpu / need8:.1f})")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
