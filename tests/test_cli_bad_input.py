"""Bad input through the real command lines (subprocess): one line on stderr naming the flag or
field, exit 2, no traceback, nothing created, nothing started, and never a hang (each call has a
timeout: a FIFO or /dev/zero as a key file must not block or read forever)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(*args: str, timeout: float = 60.0, cwd: Path | None = None):
    env = dict(os.environ, HOME=str(cwd or ROOT))
    p = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", *args], capture_output=True, text=True,
                       timeout=timeout, cwd=str(cwd or ROOT), env=env)
    return p.returncode, p.stdout, p.stderr


def _assert_one_line(rc, out, err, needle):
    assert rc == 2, (rc, err)
    assert err.count("\n") == 1 and "Traceback" not in err and needle in err, err
    return err


@pytest.fixture
def fifo(tmp_path):
    f = tmp_path / "key.fifo"
    os.mkfifo(f)
    return f


def _big_scenario(tmp_path: Path, n: int) -> Path:
    f = tmp_path / f"big{n}.toml"
    f.write_text("[formation]\npositions = %s\nbearing_edges = [[0, 1]]\n" % [[i, 0, -5] for i in range(n)])
    return f


AGENT = ["agent", "--scenario", "cube8", "--id", "0", "--mavlink", "udpout:127.0.0.1:9"]


@pytest.mark.parametrize("flag", ["--heartbeat-timeout", "--connect-timeout"])
@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "1e308"])
def test_agent_float_flags(flag, value):
    _assert_one_line(*_run(*AGENT, flag, value), flag)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "-0.5", "0"])
def test_record_flush_period(value, tmp_path):
    rc, out, err = _run("record", "--rrd", str(tmp_path / "r.rrd"), "--flush-period", value)
    _assert_one_line(rc, out, err, "--flush-period")
    assert not (tmp_path / "r.rrd").exists()


@pytest.mark.parametrize("args,needle", [
    (["simulate", "cube8", "--duration", "nan"], "--duration"),
    (["simulate", "cube8", "--dt", "inf"], "--dt"),
    (["simulate", "cube8", "--dt", "-0.01"], "--dt"),
    (["rehearse", "cube8", "--speedup", "nan"], "--speedup"),
    (["rehearse", "cube8", "--duration", "inf"], "--duration"),
    (["rehearse", "cube8", "--until-converged", "nan"], "--until-converged"),
    (["monitor", "--scenario", "cube8", "--grid-dt", "nan"], "--grid-dt"),
    (["sensors", "--vehicle", "0=udpout:127.0.0.1:9", "--hold-s", "-1"], "--hold-s"),
    (["sensors", "--vehicle", "0=udpout:127.0.0.1:9", "--telemetry-hz", "inf"], "--telemetry-hz"),
])
def test_other_float_flags(args, needle):
    _assert_one_line(*_run(*args), needle)


def test_signing_key_file_that_is_not_a_regular_file(fifo):
    for path in ("/dev/zero", str(fifo)):
        t0 = time.monotonic()
        _assert_one_line(*_run(*AGENT, "--signing-key-file", path, timeout=30), "regular file")
        assert time.monotonic() - t0 < 30


def test_agent_signing_key_flags(tmp_path):
    k = tmp_path / "k"
    k.write_text("00" * 32)
    _assert_one_line(*_run(*AGENT, "--signing-key-file", str(k), "--vehicle-key-file", str(k)), "not allowed with")
    _assert_one_line(*_run(*AGENT, "--vehicle-key-file", "/dev/zero", timeout=30), "--vehicle-key-file /dev/zero")


def test_unknown_subcommand_and_flags_one_line():
    err = _assert_one_line(*_run("nosuchcommand"), "nosuchcommand")
    assert "usage" not in err
    for cmd in (["simulate", "cube8"], ["rehearse"], ["record"], ["review", "x.rrd"], ["rigidity", "cube8"], AGENT):
        err = _assert_one_line(*_run(*cmd, "--no-such-flag"), "--no-such-flag")
        assert "usage" not in err


def test_simulate_outputs_into_a_missing_directory_fail_up_front(tmp_path):
    missing = tmp_path / "no" / "such"
    for flag, name in (("--plot", "p.png"), ("--rrd", "s.rrd")):
        t0 = time.monotonic()
        rc, out, err = _run("simulate", "cube8", "--duration", "60", flag, str(missing / name))
        _assert_one_line(rc, out, err, flag)
        assert "does not exist" in err and out == ""
        assert not (tmp_path / "no").exists()  # nothing created
        assert time.monotonic() - t0 < 30  # refused before the run, not after it


def test_simulate_refuses_what_cannot_fit_in_memory(tmp_path):
    f = tmp_path / "long.toml"
    f.write_text("[formation]\npositions = [[0, 0, -5], [3, 0, -5]]\nbearing_edges = [[0, 1], [1, 0]]\n"
                 "[sim]\nduration = 86400.0\ndt = 1e-5\n")
    for args in (["simulate", str(f), "--record-every", "1"], ["simulate", "cube8", "--runs", str(10**9)],
                 ["simulate", "lattice100", "--duration", "86400", "--dt", "0.001", "--record-every", "10",
                  "--plot", str(tmp_path / "p.png")]):
        t0 = time.monotonic()
        rc, out, err = _run(*args)
        _assert_one_line(rc, out, err, "GiB of memory")
        assert time.monotonic() - t0 < 30
    assert list(tmp_path.iterdir()) == [f]


@pytest.mark.parametrize("body,needle", [
    ("[formation]\npositions = [[0, 0, -5], [1e308, 0, -5]]\nbearing_edges = [[0, 1]]\n", "formation.positions"),
    ("[formation]\npositions = [[0, 0, -5e6], [3, 0, -5e6]]\nbearing_edges = [[0, 1]]\n", "formation.positions"),
    ("[formation]\npositions = [[0, 0, -5], [3, 0, -5]]\nbearing_edges = [[0, 1]]\n[control]\nmax_speed = inf\n",
     "control.max_speed"),
    ("[formation]\npositions = [[0, 0, -5], [3, 0, -5]]\nbearing_edges = [[0, 1]]\n[control]\nmax_rate = 1e9\n",
     "control.max_rate"),
    ("[formation]\npositions = [[0, 0, -5], [3, 0, -5]]\nbearing_edges = [[0, 1]]\n[sim]\nduration = 1e12\n",
     "sim.duration"),
    ("[formation]\npositions = [[0, 0, -5], [3, 0, -5]]\nbearing_edges = [[0, 1]]\n[safety]\n"
     "geofence_min = [-1e9, -1, -1]\ngeofence_max = [1, 1, 1]\n", "safety.geofence_min"),
])
def test_scenario_values_out_of_physical_range(tmp_path, body, needle):
    f = tmp_path / "s.toml"
    f.write_text(body)
    for cmd in (["simulate", str(f)], ["rehearse", str(f), "--run-dir", str(tmp_path / "rd")]):
        _assert_one_line(*_run(*cmd), needle)
    assert not (tmp_path / "rd").exists()


def test_rehearse_checks_everything_before_starting_children(tmp_path):
    """300 vehicles, bad --serve / --seed / --run-dir: refused before anything starts (no run dir,
    no log of a child), quickly."""
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    rd = tmp_path / "rd"
    try:
        cases = [
            ([str(_big_scenario(tmp_path, 300)), "--run-dir", str(rd)], "at most 254"),
            (["cube8", "--serve", "0", "--run-dir", str(rd)], "--serve"),
            (["cube8", "--serve", "70000", "--run-dir", str(rd)], "--serve"),
            (["cube8", "--serve", str(busy.getsockname()[1]), "--run-dir", str(rd)], "--serve"),
            (["cube8", "--seed", "-1", "--run-dir", str(rd)], "--seed"),
            (["cube8", "--run-dir", str(a_file)], "--run-dir"),
            (["cube8", "--run-dir", str(a_file / "sub")], "--run-dir"),
        ]
        for args, needle in cases:
            t0 = time.monotonic()
            _assert_one_line(*_run("rehearse", *args), needle)
            assert time.monotonic() - t0 < 30
            assert not rd.exists(), args
    finally:
        busy.close()
    assert a_file.read_text() == "x"
