"""`swarm-bridge rehearse --hosts K` and `swarm-bridge router --connect`: bad input is one line on
stderr and exit 2, before any namespace or process is made."""

from __future__ import annotations

import subprocess
import sys

import pytest

CLI = [sys.executable, "-m", "swarm_bridge.cli"]


@pytest.mark.parametrize("args, needle", [
    (["rehearse", "--hosts", "0"], "--hosts 0"),
    (["rehearse", "--hosts", "2", "--law", "gradient"], "--law"),
    (["rehearse", "tetra4", "--hosts", "5"], "more hosts than"),
    (["rehearse", "--hosts", "2", "--speedup", "5"], "speedup"),
    (["router", "--listen", "tcp/127.0.0.1:1", "--connect", "nonsense"], "nonsense"),
])
def test_bad_input_is_one_line(args, needle):
    r = subprocess.run(CLI + args, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
