"""Recordings opened in rerun's real native viewer, looked at as a user would.

Xvfb gives the viewer an X display and Mesa's lavapipe (mesa-vulkan-drivers) a software Vulkan
device; `rerun.experimental.ViewerClient` spawns the viewer, opens each file, sets the time
cursor and takes a screenshot of every view of the recording's blueprint. A view is empty if
none of its pixels is coloured: rerun draws its chrome (background, grid, axes, tick labels,
time cursor, table text) in greys, and every piece of data in a colour (series lines, arrows,
edges, trails, the table's level column), so an empty view has no pixel with chroma
(max - min of R, G, B) above CHROMA, and a view with data has a good many. Also: the viewer
reports no error for any view.

Recordings: cube8 and tetra4-mixed from real short rehearsals (`swarm-bridge rehearse`, every
process), lattice100 from the recorder's writer fed a rehearsal's traffic (a 100-process
rehearsal does not fit this 2-core machine; tests/recording_traffic.py). The screenshots
(whole window and per view) are left in the test's tmp dir, and copied to
$SWARM_BRIDGE_SCREENSHOTS if that is set, to be looked at.

Skipped only when no Xvfb binary exists (.ci/run installs xvfb and mesa-vulkan-drivers).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from controllers.scenario import load_scenario

from recording_traffic import record_like_a_rehearsal

pytestmark = pytest.mark.timeout(600)

CHROMA = 60  # 0..255: a grey is below it, rerun's data colours far above
MIN_COLOURED = 0.001  # fraction of a view's pixels: an empty view has 0, one line of data ~0.3 %
SCREEN = "3400x2500x24"  # larger than the viewer's 1600x1200 window, so the pointer (screen centre) is off it
CLI = [sys.executable, "-c", "import sys; from swarm_bridge.cli import main; sys.exit(main(sys.argv[1:]))"]


def _xvfb():
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb mesa-vulkan-drivers; .ci/run does this as root)")
    r, w = os.pipe()
    proc = subprocess.Popen([exe, "-displayfd", str(w), "-screen", "0", SCREEN, "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    os.close(w)
    with os.fdopen(r) as f:
        display = f.readline().strip()
    assert display.isdigit(), "Xvfb gave no display number"
    return proc, f":{display}"


def _rehearse(tmp_path, name, duration):
    rrd = tmp_path / f"{name}.rrd"
    env = dict(os.environ, HOME=str(tmp_path / "home"))
    (tmp_path / "home").mkdir(exist_ok=True)
    env.pop("DISPLAY", None)
    proc = subprocess.run(CLI + ["rehearse", name, "--duration", str(duration), "--rrd", str(rrd), "--json",
                                 "--quiet", "--run-dir", str(tmp_path / f"run-{name}")],
                          capture_output=True, text=True, env=env, timeout=240)
    assert rrd.exists(), proc.stderr[-3000:]
    return rrd, json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """name -> path of its recording, made on first use."""
    d = tmp_path_factory.mktemp("rec")
    made = {}

    def get(name):
        if name not in made:
            if name == "lattice100":
                made[name] = d / "lattice100.rrd"
                record_like_a_rehearsal(load_scenario(name), made[name], duration=2.0)
            else:
                made[name], _ = _rehearse(d, name, 4.0)
        return made[name]
    return get


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    from swarm_bridge.procs import free_tcp_port

    xvfb, display = _xvfb()
    old = {k: os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "XDG_RUNTIME_DIR")}
    runtime = tmp_path_factory.mktemp("xdg")
    os.chmod(runtime, 0o700)
    os.environ.update(DISPLAY=display, XDG_RUNTIME_DIR=str(runtime))
    os.environ.pop("WAYLAND_DISPLAY", None)
    client = None
    try:
        from rerun.experimental import ViewerClient

        exe = os.path.join(os.path.dirname(sys.executable), "rerun")  # the venv's viewer, PATH or not
        client = ViewerClient.spawn(port=free_tcp_port(), hide_welcome_screen=True, detach_process=False,
                                    memory_limit="2GiB", executable_path=exe if os.path.exists(exe) else None)
        deadline = time.monotonic() + 60
        while True:
            try:
                client.get_state()
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        yield client
    finally:
        if client is not None:
            try:
                client.quit(timeout=10)
            except Exception:
                pass
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        xvfb.send_signal(signal.SIGTERM)
        try:
            xvfb.wait(10)
        except subprocess.TimeoutExpired:
            xvfb.kill()
            xvfb.wait(10)


def coloured_fraction(png: bytes) -> float:
    import matplotlib.image as mpimg

    a = mpimg.imread(io.BytesIO(png), format="png")[..., :3]
    a = np.asarray(a * 255 if a.dtype != np.uint8 else a, dtype=np.int16)
    return float(np.mean(a.max(axis=-1) - a.min(axis=-1) > CHROMA))


def _open(client, path):
    res = client.open(str(path))
    assert res.store_ids, f"viewer opened nothing from {path}"
    deadline = time.monotonic() + 120
    while client.get_state().loading:
        assert time.monotonic() < deadline, "viewer still loading after 120 s"
        time.sleep(0.5)
    return res.store_ids[0]


def _look(client, path, store, t_s, out_dir):
    """Set the cursor at t_s (sim_time), screenshot window and views; -> {view name: coloured fraction}."""
    from swarm_bridge.recording import layout as L

    client.set_time(L.SIM_TIME, duration=t_s, play_state="paused", recording=store)
    time.sleep(2.0)  # a few frames of the software rasterizer
    state = client.get_state()
    names = {name for name, *_ in L.view_queries()}
    views = [v for v in state.views if v.name in names]
    assert {v.name for v in views} == names, f"viewer shows {[v.name for v in state.views]}, expected {names}"
    stem = os.path.basename(str(path)).removesuffix(".rrd")
    client.save_screenshot(str(out_dir / f"{stem}.png"))
    frac = {}
    for v in views:
        assert v.visible
        assert not [r for r in v.reports if r.severity == "error"], (v.name, v.reports)
        png = client.take_screenshot(v.view_id)
        (out_dir / f"{stem}-{v.name.split()[0].strip(':')}.png").write_bytes(png)
        frac[v.name] = coloured_fraction(png)
    dest = os.environ.get("SWARM_BRIDGE_SCREENSHOTS")
    if dest:
        os.makedirs(dest, exist_ok=True)
        for f in out_dir.glob(f"{stem}*.png"):
            shutil.copy(f, dest)
    return frac


@pytest.mark.parametrize("name", ["cube8", "tetra4-mixed", "lattice100"])
def test_every_view_shows_data_in_the_real_viewer(viewer, recording, name, tmp_path):
    from swarm_bridge.recording import review as RV

    path = recording(name)
    rep = RV.review(RV.load(path))
    store = _open(viewer, path)
    t = rep["t_start"] + 0.75 * (rep["t_end"] - rep["t_start"])
    frac = _look(viewer, path, store, t, tmp_path)
    empty = {v: f for v, f in frac.items() if f < MIN_COLOURED}
    assert not empty, f"{name}: empty views {empty} (screenshots in {tmp_path})"
    viewer.close(store_ids=[store])


def test_an_empty_view_is_seen_as_empty(viewer, tmp_path):
    """The check can fail: a recording without setpoints leaves that plot blank (chrome only)."""
    import rerun as rr

    from swarm_bridge.recording import layout as L

    path = tmp_path / "partial.rrd"
    rec = rr.RecordingStream(L.APP_ID, recording_id="partial")
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=L.blueprint())
    L.log_statics(rec, 2, None, "rehearsal")
    t = np.arange(0.0, 5.0, 0.1)
    idx = L.time_columns(t)
    L.send_scalars(rec, L.METRIC_LOG10, idx, L.log10_errors(np.tile([0.1, 0.1, 0.1, 0.1], (len(t), 1)) * np.exp(-t)[:, None], 1e-3))
    for i in range(2):
        L.send_scalars(rec, L.latency_path(i), idx, np.tile([2.0, 20.0], (len(t), 1)))
    rec.flush()
    rec.disconnect()
    store = _open(viewer, path)
    frac = _look(viewer, path, store, 2.5, tmp_path)
    viewer.close(store_ids=[store])
    names = [name for name, *_ in L.view_queries()]
    assert frac[names[1]] >= MIN_COLOURED  # the log10 errors
    assert frac[[n for n in names if n.startswith("loop")][0]] >= MIN_COLOURED
    assert frac[[n for n in names if n.startswith("setpoints")][0]] == 0.0
    assert frac[[n for n in names if n.startswith("world")][0]] == 0.0
