"""`swarm-bridge sensors` against real ArduCopter SITL (ArduPilot master, ../shared/autopilots):
two instances started at homes 20 m apart, each its own EKF origin; the sensors read them over
SERIAL1 (TCP 5762 + 10 I), put them in one frame about vehicle 0's home, and measure the bearing
and range between them. Needs the build: SWARM_BRIDGE_ARDUCOPTER (path of `arducopter`) or the shared
one; skipped with the reason otherwise. Instance numbers come from lock files under /tmp, so two
test runs (or a flight) cannot share ports."""

from __future__ import annotations

import fcntl
import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from controllers import geodesy, so3
from controllers.scenario import parse_scenario
from swarm_bridge.autopilot_sitl import default_binary
from swarm_bridge.bus.schema import Camera, Pose, Range, decode
from swarm_bridge.sensors import GroundSensors, SensorsOptions

ROOT = Path(__file__).resolve().parent.parent
BINARY = default_binary("ardupilot") or ROOT.parent / "shared" / "autopilots" / "ardupilot" / "arducopter"
PARM = Path(os.environ.get("SWARM_BRIDGE_ARDUCOPTER_PARM", BINARY.parent / "copter.parm"))

pytestmark = pytest.mark.skipif(not (BINARY.is_file() and os.access(BINARY, os.X_OK) and PARM.is_file()),
                                reason=f"no ArduCopter SITL build at {BINARY} (set SWARM_BRIDGE_ARDUCOPTER to one; "
                                       f"copter.parm beside it or SWARM_BRIDGE_ARDUCOPTER_PARM)")

HOME0 = geodesy.Geodetic(-35.363261, 149.165230, 584.0)  # ArduPilot's CMAC
EAST_M = 20.0
# 20 m east at this latitude: dlon = 20 / (N cos lat) in radians
_N = 6378137.0 / math.sqrt(1 - 6.69437999014e-3 * math.sin(math.radians(HOME0.lat_deg)) ** 2)
HOME1 = geodesy.Geodetic(HOME0.lat_deg, HOME0.lon_deg + math.degrees(EAST_M / (_N * math.cos(math.radians(HOME0.lat_deg)))),
                         HOME0.alt_m)

SCENARIO = """
name = "pair2"
[formation]
positions = [[0.0, 0.0, -5.0], [0.0, 20.0, -5.0]]
bearing_edges = [[0, 1], [1, 0]]
[sensors]
max_range_m = 100.0
rate_hz = 20.0
"""


def _ports_free(I: int) -> bool:
    for port in (5760 + 10 * I, 5762 + 10 * I, 5763 + 10 * I):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def _claim_instances(k: int, lo: int = 40, hi: int = 90) -> list:
    """k instance numbers, each held by an flock on /tmp/arducopter-sitl-<I>.lock (the convention
    for every test or flight that starts ArduCopter SITL here) and with free TCP ports."""
    held = []
    for I in range(lo, hi):
        f = open(f"/tmp/arducopter-sitl-{I}.lock", "w")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if not _ports_free(I):
            f.close()
            continue
        held.append((I, f))
        if len(held) == k:
            return held
    for _, f in held:
        f.close()
    pytest.skip("no free ArduCopter SITL instance numbers")


def _start(I: int, sysid: int, home: geodesy.Geodetic, yaw_deg: float, workdir: Path) -> subprocess.Popen:
    d = workdir / f"i{I}"
    d.mkdir()
    return subprocess.Popen(
        [str(BINARY), "--model", "+", "--speedup", "1", "--defaults", str(PARM), f"-I{I}", "--serial0", "tcp:0",
         "--sysid", str(sysid), "--home", f"{home.lat_deg:.9f},{home.lon_deg:.9f},{home.alt_m:g},{yaw_deg:g}", "-w"],
        cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def test_sensors_measure_two_arducopters_at_homes_20m_apart():
    sc = parse_scenario(SCENARIO, "pair2.toml")
    held = _claim_instances(2)
    workdir = Path(tempfile.mkdtemp(prefix="flys-arducopter-"))
    procs = []
    msgs: list = []
    lock = threading.Lock()

    def sink(key, payload):
        with lock:
            msgs.append(decode(payload, sc.n))

    try:
        yaws = (0.0, 90.0)
        for k, ((I, _), home) in enumerate(zip(held, (HOME0, HOME1))):
            procs.append(_start(I, k + 1, home, yaws[k], workdir))
        opts = SensorsOptions(scenario=sc, vehicles={k: f"tcp:127.0.0.1:{5762 + 10 * I}" for k, (I, _) in enumerate(held)},
                              run_id="ac", sink=sink)
        gs = GroundSensors(opts)
        th = threading.Thread(target=gs.run, daemon=True)
        with gs:
            th.start()
            # boot ~1 s, EKF origin and home after GPS lock (7-42 s measured here), then 10 s of measuring
            t0 = time.monotonic()
            while time.monotonic() - t0 < 90 and (gs.origin is None or min(gs.counts["measured"]) < 200):
                time.sleep(0.5)
            gs.request_stop()
            th.join(10)
        st = gs.stats()
        assert gs.origin is not None, f"no HOME_POSITION from vehicle 0 in 90 s: {st}"
        # the origin is vehicle 0's home: ArduPilot reports the --home point (AMSL altitude)
        assert abs(gs.origin.lat_deg - HOME0.lat_deg) < 1e-5 and abs(gs.origin.lon_deg - HOME0.lon_deg) < 1e-5
        assert min(st["measured"]) >= 200, st
        with lock:
            cams = [m for m in msgs if isinstance(m, Camera)]
            rngs = [m for m in msgs if isinstance(m, Range)]
            poses = [m for m in msgs if isinstance(m, Pose)]
        # steady state on the ground: the last 100 exposures of each
        for a, (j, yaw_deg) in enumerate(((1, 0.0), (0, 90.0))):
            mine = [m for m in cams if m.agent == a][-100:]
            assert all(m.ids.tolist() == [j] for m in mine)
            b = np.array([m.b_body[0] for m in mine])
            # b_ij points from j to i: vehicle 1 is 20 m east of vehicle 0, so b_01 = west in the NED
            # frame, rotated into each one's body frame by its heading (0 and 90 deg, level on the ground)
            u_ned = np.array([0.0, -1.0, 0.0]) if a == 0 else np.array([0.0, 1.0, 0.0])
            R = so3.yaw_matrix(np.array(math.radians(yaw_deg)))
            b_expect = R.T @ u_ned
            R_exp = so3.quat_wxyz_to_matrix(np.array([m.q_ned_body for m in mine]))
            # in the shared NED frame (the exposure attitude rotates the bearing back): only the
            # positions matter. ArduPilot's EKF puts a standing vehicle within ~0.2 m of its --home
            # (SITL GPS), so the direction is within 2 x 0.2 / 20 = 0.02
            err_ned = np.linalg.norm(np.einsum("kij,kj->ki", R_exp, b) - u_ned, axis=1)
            # in the body frame the EKF's heading enters too: within 5 deg (0.087 rad) of --home's yaw
            yaw = np.degrees(np.arctan2(R_exp[:, 1, 0], R_exp[:, 0, 0]))
            err_yaw = np.abs((yaw - yaw_deg + 180.0) % 360.0 - 180.0)
            err = np.linalg.norm(b - b_expect, axis=1)
            print(f"agent {a}: NED direction error {err_ned.max():.2e}, heading error {err_yaw.max():.2f} deg, "
                  f"body-frame error {err.max():.2e}")
            assert err_ned.max() < 0.02 and err_yaw.max() < 5.0
            assert err.max() < 0.02 + math.radians(5.0)
        r = np.array([m.r_m[0] for m in rngs if len(m.r_m)][-100:])
        assert np.all(np.abs(r - EAST_M) < 1.0), r[:5]
        # jitter between consecutive exposures: telemetry quantization and EKF noise, not timing
        b0 = np.array([m.b_body[0] for m in cams if m.agent == 0][-100:])
        jitter = np.linalg.norm(np.diff(b0, axis=0), axis=1).max()
        assert jitter < 0.01, jitter
        p1 = [m for m in poses if m.agent == 1][-1]
        np.testing.assert_allclose(p1.p_ned[:2], [0.0, EAST_M], atol=1.0)
        print(f"ArduCopter x2: origin after {st['before_origin']} samples; measured {st['measured']}, "
              f"stale {st['stale']}; range {r.mean():.3f} +- {r.std():.3f} m; bearing jitter {jitter:.2e}")
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        for _, f in held:
            f.close()
        shutil.rmtree(workdir, ignore_errors=True)
