"""Importing the packages changes nothing process-wide: no environment variable set (pymavlink's
MAVLINK20 / MAVLINK_DIALECT), no `mavutil` loaded (its import picks a dialect). Opening a link
does that, explicitly (`mavlink_link.use_mavlink2`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_PROBE = r"""
import importlib, json, os, pkgutil, sys
before = dict(os.environ)
names, changed = [], {}
for pkg in ("controllers", "sitl", "swarm_bridge"):
    names.append(pkg)
    for info in pkgutil.walk_packages(importlib.import_module(pkg).__path__, pkg + "."):
        names.append(info.name)
for n in names:
    importlib.import_module(n)
    now = dict(os.environ)
    if now != before:
        changed[n] = sorted(k for k in set(now) | set(before) if now.get(k) != before.get(k))
        before = now
print(json.dumps({"modules": names, "changed": changed, "mavutil": "pymavlink.mavutil" in sys.modules}))
"""


def _probe(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.splitlines()[-1])


def test_importing_every_package_module_leaves_the_environment_unchanged():
    env = {k: v for k, v in os.environ.items() if k not in ("MAVLINK20", "MAVLINK_DIALECT")}
    got = _probe(env)
    assert {"sitl.mav", "swarm_bridge.mavlink_link", "swarm_bridge.setpoints", "swarm_bridge.sensors"} <= set(got["modules"])
    assert got["changed"] == {}
    assert not got["mavutil"]


def test_use_mavlink2_is_the_explicit_setup():
    code = ("import os; from swarm_bridge.mavlink_link import mavlink, use_mavlink2; "
            "assert 'MAVLINK20' not in os.environ; m = use_mavlink2(); "
            "assert os.environ['MAVLINK20'] == '1' and m.mavlink is mavlink and mavlink.WIRE_PROTOCOL_VERSION == '2.0'")
    env = {k: v for k, v in os.environ.items() if k not in ("MAVLINK20", "MAVLINK_DIALECT")}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_setpoints_is_pure():
    """swarm_bridge.setpoints returns plain values: importing it loads no pymavlink."""
    code = ("import sys, swarm_bridge.setpoints; bad = sorted(m for m in sys.modules if m.startswith('pymavlink')); "
            "assert not bad, bad")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
