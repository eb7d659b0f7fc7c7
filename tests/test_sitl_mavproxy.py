"""MAVProxy (a real ground station, optional: not a project dependency) connects headless to a
swarm-sitl vehicle, forwards it to a pymavlink GCS that arms it through MAVProxy, and records a
.tlog that pymavlink reads back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("MAVProxy")

from sitl.testing import SitlProcess, free_udp_base  # noqa: E402
import sitl_peer  # noqa: E402,F401  (sets MAVLINK20 before mavutil)
from pymavlink import mavutil  # noqa: E402


def _mavproxy_cmd() -> list[str]:
    script = Path(sys.executable).with_name("mavproxy.py")
    return [sys.executable, str(script)] if script.exists() else [sys.executable, "-m", "MAVProxy.mavproxy"]


def test_mavproxy_headless_records_a_tlog(tmp_path):
    base = free_udp_base(8)
    out_port = free_udp_base(1)
    tlog = tmp_path / "flight.tlog"
    env = dict(os.environ, MAVLINK20="1", HOME=str(tmp_path))
    with SitlProcess("cube8", "--base-port", str(base), "--speedup", "2"):
        gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{out_port}", source_system=254, source_component=190,
                                         dialect="common")
        mp_log = open(tmp_path / "mavproxy.log", "w")
        mp = subprocess.Popen(
            _mavproxy_cmd() + [f"--master=udpout:127.0.0.1:{base}", f"--out=udpout:127.0.0.1:{out_port}",
                               "--daemon", "--nowait", "--mav20", "--non-interactive",
                               f"--state-basedir={tmp_path}", f"--logfile={tlog}"],
            cwd=tmp_path, env=env, stdout=mp_log, stderr=subprocess.STDOUT, start_new_session=True)
        mp_log.close()
        try:
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=20)
            assert hb is not None and hb.get_srcSystem() == 1 and hb.autopilot == 12, (tmp_path / "mavproxy.log").read_text()
            ack = None
            t_end = time.monotonic() + 10
            while ack is None and time.monotonic() < t_end:
                gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
            assert ack is not None and ack.command == 400 and ack.result == 0
            t_end = time.monotonic() + 5
            while time.monotonic() < t_end:
                m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
                if m is not None and m.get_srcSystem() == 1 and m.base_mode & 128:
                    break
            else:
                pytest.fail("armed state not seen through MAVProxy")
        finally:
            if mp.poll() is None:
                os.killpg(mp.pid, signal.SIGINT)
                try:
                    mp.wait(5)
                except subprocess.TimeoutExpired:
                    os.killpg(mp.pid, signal.SIGKILL)
                    mp.wait()
            gcs.close()
    assert tlog.exists() and tlog.stat().st_size > 1000
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    types: dict[str, int] = {}
    acks = []
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_srcSystem() != 1:
            continue
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
        if m.get_type() == "COMMAND_ACK":
            acks.append((m.command, m.result))
    assert types.get("HEARTBEAT", 0) >= 2 and types.get("ATTITUDE", 0) >= 20 and types.get("LOCAL_POSITION_NED", 0) >= 5
    assert (400, 0) in acks
