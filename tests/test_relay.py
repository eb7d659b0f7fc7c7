"""swarm_bridge.relay: a TCP relay on loopback adds its one-way delay in each direction, keeps
the byte stream intact and in order, and stops on SIGTERM (exit 0)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

from swarm_bridge import procs
from swarm_bridge.relay import READY


def _echo_server() -> tuple[socket.socket, int]:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def run():
        conn, _ = srv.accept()
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    threading.Thread(target=run, daemon=True).start()
    return srv, srv.getsockname()[1]


def test_relay_delays_both_ways_and_keeps_the_stream(tmp_path):
    srv, port = _echo_server()
    listen = procs.free_tcp_port()
    delay_ms = 40.0
    log = open(tmp_path / "relay.log", "w+")
    p = subprocess.Popen([sys.executable, "-m", "swarm_bridge.relay", "--listen", f"127.0.0.1:{listen}",
                          "--to", f"127.0.0.1:{port}", "--delay-ms", str(delay_ms)], stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 20
        while READY not in (tmp_path / "relay.log").read_text():
            assert p.poll() is None and time.monotonic() < deadline, (tmp_path / "relay.log").read_text()
            time.sleep(0.05)
        c = socket.create_connection(("127.0.0.1", listen), timeout=5)
        payload = bytes(range(256)) * 400  # 100 kB: several chunks
        rtts = []
        for _ in range(3):
            t0 = time.monotonic()
            c.sendall(payload)
            got = b""
            while len(got) < len(payload):
                got += c.recv(65536)
            rtts.append(time.monotonic() - t0)
            assert got == payload
        # the relay delays the request and the echo: a round trip takes at least 2 x delay
        assert min(rtts) >= 2 * delay_ms / 1e3
        c.close()
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
        srv.close()
        log.close()
