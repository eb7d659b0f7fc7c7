"""Real autopilot SITL processes for a rehearsal: ArduCopter and PX4 (SIH), one per vehicle.

    fleet = AutopilotFleet(["ardupilot", "px4", ...], homes, binaries, run_dir, supervisor)
    fleet.start()            # every instance in its own working directory and process group
    fleet.agent_url(i)       # the agent's MAVLink link to vehicle i
    fleet.sensors_url(i)     # a second link for the ground-station sensors
    fleet.close()            # stop them all (the supervisor's stop path does too); release instances

Vehicle i (agent i) runs as instance number k of its autopilot, chosen so that two runs on one
machine cannot collide: k is reserved by an exclusive lock on /tmp/swarm-bridge-<kind>-<k>.lock
(held until close) and taken only if every port the instance uses is free and (PX4) no PX4
server holds /tmp/px4_lock-<k>.

- ArduCopter (`arducopter`, beside it `copter.parm`): `--model + --speedup 1 --defaults copter.parm
  -I<k> --serial0 tcp:0 --sysid <i+1> --home LAT,LON,ALT,YAW -w` in `<run_dir>/ap<i>/`. MAVLink
  over TCP: SERIAL0 5760 + 10k (the agent), SERIAL1 5762 + 10k (the sensors); 5763 + 10k and the
  simulator's UDP 5501 + 10k are also its.
- PX4 (`bin/px4`, beside it `../etc`): `PX4_SIM_MODEL=sihsim_quadx PX4_HOME_LAT/LON/ALT=...
  bin/px4 -i <k> -d ETC` in `<run_dir>/ap<i>/`. k in 0..9 (above 9 every instance sends its
  offboard link to the same port 14549). UDP: offboard 14580 + k -> 14540 + k (the agent binds
  `udpin:127.0.0.1:14540+k`), GCS 18570 + k (the sensors, `udpout:`), and 14280, 14030, 13030,
  13280, 19450, 19410 + k; files /tmp/px4-sock-<k>, /tmp/px4_lock-<k>. MAV_SYS_ID = k + 1 (set
  by its startup script). SIH has no heading parameter: it starts facing north.
  With `px4_rtk` (rehearse --px4-gnss rtk) PX4 SIH's own GPS is replaced by an RTK-grade fix of
  SIH's ground truth: one `gnss` child (`python -m sitl.px4_gnss`, the simulated receiver; its
  docstring says why) serves every PX4 instance over SIH's MAVLink link (19450 + k -> 19410 + k),
  and each instance starts with PX4_RTK_PARAMS (environment PX4_PARAM_*, applied by PX4's
  startup script).

Homes come from the scenario: vehicle i stands below its [initial] position, placed about the
shared origin (`homes_from_scenario`), heading its initial yaw.
"""

from __future__ import annotations

import fcntl
import math
import os
import socket
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers import so3
from controllers.geodesy import Geodetic, ned_to_geodetic
from controllers.scenario import Scenario

from . import procs
from .errors import UserError
from .rehearsal_children import PX4_GNSS_READY, child_argv

__all__ = ["KINDS", "DEFAULT_ORIGIN", "Home", "homes_from_scenario", "parse_autopilots", "resolve_binaries",
           "AutopilotFleet", "default_binary"]

KINDS = ("ardupilot", "px4")
DEFAULT_ORIGIN = Geodetic(-35.363261, 149.165230, 584.0)  # ArduPilot's SITL default (CMAC, Canberra)
_ENV_BINARY = {"ardupilot": "SWARM_BRIDGE_ARDUCOPTER", "px4": "SWARM_BRIDGE_PX4"}
_SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "autopilots"
_DEFAULT_BINARY = {"ardupilot": _SHARED / "ardupilot" / "arducopter", "px4": _SHARED / "px4" / "bin" / "px4"}
PX4_MAX_INSTANCE = 9
# PX4 parameters of a SIH instance fed by the RTK receiver (sitl/px4_gnss.py):
# - MAV_USEHILGPS 1: take HIL_GPS outside HIL mode (from the vehicle's own system id);
# - SENS_EN_GPSSIM 2: sensor_gps_sim not started (the startup script starts it only for 1; 0 is
#   the parameter's default, which `param set` drops, and the airframe's set-default 1 then wins);
# - EKF2_GPS_P_NOISE / EKF2_GPS_V_NOISE: floors under the receiver's reported eph (0.02 m) and
#   PX4's fixed HIL_GPS speed accuracy (0.25 m/s), so EKF2 weights the fix as the RTK fix it is;
# - EKF2_ACC_NOISE / EKF2_GYR_NOISE: SIH v1.16's IMU noise under thrust, per 4 ms sample,
#   (0.5, 1.7, 1.4) m/s^2 and (0.14, 0.07, 0.03) rad/s, is far above EKF2's defaults (0.35, 0.015):
#   with the defaults EKF2 trusts its inertial prediction and its tilt drifts (1.0 and 0.1 are the
#   parameters' maxima).
PX4_RTK_PARAMS = {"MAV_USEHILGPS": "1", "SENS_EN_GPSSIM": "2", "EKF2_GPS_P_NOISE": "0.01",
                  "EKF2_GPS_V_NOISE": "0.05", "EKF2_ACC_NOISE": "1.0", "EKF2_GYR_NOISE": "0.1"}
ARDUPILOT_MAX_INSTANCE = 60


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_m: float
    yaw_deg: float


def homes_from_scenario(sc: Scenario, origin: Geodetic) -> list[Home]:
    """Vehicle i's home: on the origin's level (h0) below its [initial] position, heading its
    initial yaw. (The shared frame's z = 0 is the ground.)"""
    p0, R0 = sc.initial_state(0)
    ground = np.column_stack([p0[:, :2], np.zeros(sc.n)])
    lat, lon, alt = ned_to_geodetic(ground, origin)
    yaw = np.degrees(so3.matrix_to_euler_zyx(R0)[2])
    return [Home(float(lat[i]), float(lon[i]), float(alt[i]), float(yaw[i]) % 360.0) for i in range(sc.n)]


def parse_autopilots(text: str, n: int) -> list[str]:
    """'px4' | 'ardupilot' (every vehicle) or a per-vehicle list 'px4,ardupilot,...' of n names."""
    kinds = [k.strip() for k in str(text).split(",")]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise UserError(f"--autopilot {text!r}: {bad[0]!r} is not one of {', '.join(KINDS)}")
    if len(kinds) == 1:
        return kinds * n
    if len(kinds) != n:
        raise UserError(f"--autopilot {text!r}: {len(kinds)} names for {n} vehicles (give one, or one per vehicle)")
    return kinds


def default_binary(kind: str) -> Path | None:
    """The build a test or a user gets without --sitl-binary: $SWARM_BRIDGE_ARDUCOPTER /
    $SWARM_BRIDGE_PX4, else ../shared/autopilots/... beside the project; None if neither exists."""
    env = os.environ.get(_ENV_BINARY[kind])
    p = Path(env) if env else _DEFAULT_BINARY[kind]
    return p if p.is_file() else None


def resolve_binaries(specs: list[str], kinds: list[str]) -> dict[str, Path]:
    """--sitl-binary values: PATH (its kind from the file name: arducopter / px4) or KIND=PATH.
    -> kind -> path for every kind in `kinds`."""
    out: dict[str, Path] = {}
    for spec in specs:
        kind, sep, path = spec.partition("=")
        if not sep:
            path = spec
            name = Path(spec).name.lower()
            kind = "ardupilot" if "copter" in name or "ardu" in name else "px4" if "px4" in name else ""
            if not kind:
                kinds_set = sorted(set(kinds))
                if len(kinds_set) != 1:
                    raise UserError(f"--sitl-binary {spec}: say which autopilot it is (ardupilot=PATH or px4=PATH)")
                kind = kinds_set[0]
        if kind not in KINDS:
            raise UserError(f"--sitl-binary {spec}: {kind!r} is not one of {', '.join(KINDS)}")
        p = Path(path)
        if not p.is_file() or not os.access(p, os.X_OK):
            raise UserError(f"--sitl-binary {spec}: not an executable file")
        if kind == "ardupilot" and not (p.parent / "copter.parm").is_file():
            raise UserError(f"--sitl-binary {spec}: copter.parm (ArduCopter's SITL defaults) must lie beside it")
        if kind == "px4" and not (p.parent.parent / "etc").is_dir():
            raise UserError(f"--sitl-binary {spec}: PX4's etc/ directory must lie at ../etc")
        out[kind] = p
    missing = sorted(set(kinds) - set(out))
    if missing:
        raise UserError(f"--sitl-binary: no build given for {missing[0]} (add {missing[0]}=PATH)")
    return out


def _port_free(port: int, sock_type: int) -> bool:
    """Whether 127.0.0.1:port can be bound now (sock_type: socket.SOCK_STREAM or SOCK_DGRAM)."""
    with socket.socket(socket.AF_INET, sock_type) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _ports(kind: str, k: int) -> tuple[list[int], list[int]]:
    """(TCP ports, UDP ports) instance k of `kind` uses."""
    if kind == "ardupilot":
        return [5760 + 10 * k, 5762 + 10 * k, 5763 + 10 * k], [5501 + 10 * k]
    return [], [14580 + k, 14540 + k, 18570 + k, 14280 + k, 14030 + k, 13030 + k, 13280 + k, 19450 + k, 19410 + k]


def _px4_server_running(k: int) -> bool:
    path = f"/tmp/px4_lock-{k}"
    if not os.path.exists(path):
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


class _Reservation:
    """An instance number held by an exclusive lock file until release()."""

    def __init__(self, kind: str, k: int, fd: int) -> None:
        self.kind, self.k, self.fd = kind, k, fd

    def release(self) -> None:
        if self.fd >= 0:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
                self.fd = -1


def reserve_instance(kind: str, taken: set[int]) -> _Reservation:
    top = PX4_MAX_INSTANCE if kind == "px4" else ARDUPILOT_MAX_INSTANCE
    # start past the instance numbers people use by hand (0, 1, ...) when the range allows it
    first = 1 if kind == "px4" else 10
    for k in list(range(first, top + 1)) + list(range(0, first)):
        if k in taken:
            continue
        fd = os.open(f"/tmp/swarm-bridge-{kind}-{k}.lock", os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        tcp, udp = _ports(kind, k)
        free = all(_port_free(p, socket.SOCK_STREAM) for p in tcp) and all(_port_free(p, socket.SOCK_DGRAM) for p in udp)
        if free and not (kind == "px4" and _px4_server_running(k)):
            return _Reservation(kind, k, fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
    raise procs.ChildError(kind, f"no free {kind} SITL instance number (0..{top}): another run holds them all")


class AutopilotFleet:
    """N autopilot SITL children of one rehearsal (see the module docstring)."""

    def __init__(self, kinds: list[str], homes: list[Home], binaries: dict[str, Path], run_dir: Path,
                 sup: procs.Supervisor, px4_rtk: bool = False) -> None:
        self.kinds = list(kinds)
        self.px4_rtk = px4_rtk
        self.homes = homes
        self.binaries = binaries
        self.run_dir = Path(run_dir)
        self.sup = sup
        self.res: list[_Reservation] = []
        self.children: list[procs.Child] = []  # vehicle i's autopilot process
        self.gnss: procs.Child | None = None  # the RTK receiver of every PX4 instance

    def instance(self, i: int) -> int:
        return self.res[i].k

    def agent_url(self, i: int) -> str:
        k = self.res[i].k
        return f"tcp:127.0.0.1:{5760 + 10 * k}" if self.kinds[i] == "ardupilot" else f"udpin:127.0.0.1:{14540 + k}"

    def sensors_url(self, i: int) -> str:
        k = self.res[i].k
        return f"tcp:127.0.0.1:{5762 + 10 * k}" if self.kinds[i] == "ardupilot" else f"udpout:127.0.0.1:{18570 + k}"

    def argv_env(self, i: int) -> tuple[list[str], dict[str, str], Path]:
        kind, k, h = self.kinds[i], self.res[i].k, self.homes[i]
        wd = self.run_dir / f"ap{i}"
        wd.mkdir(parents=True, exist_ok=True)
        binary = self.binaries[kind]
        if kind == "ardupilot":
            argv = [str(binary), "--model", "+", "--speedup", "1", "--defaults", str(binary.parent / "copter.parm"),
                    f"-I{k}", "--serial0", "tcp:0", "--sysid", str(i + 1),
                    "--home", f"{h.lat_deg:.8f},{h.lon_deg:.8f},{h.alt_m:.3f},{h.yaw_deg:.1f}", "-w"]
            return argv, {}, wd
        root = px4_root(self.run_dir, binary)
        etc = root / "etc"
        binary = root / "bin" / "px4"
        env = {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_HOME_LAT": f"{h.lat_deg:.8f}", "PX4_HOME_LON": f"{h.lon_deg:.8f}",
               "PX4_HOME_ALT": f"{h.alt_m:.3f}"}
        if self.px4_rtk:
            env.update({f"PX4_PARAM_{k}": v for k, v in PX4_RTK_PARAMS.items()})
        return [str(binary), "-i", str(k), "-d", str(etc)], env, wd

    def start(self) -> None:
        taken: dict[str, set[int]] = {k: set() for k in KINDS}
        for kind in self.kinds:
            r = reserve_instance(kind, taken[kind])
            taken[kind].add(r.k)
            self.res.append(r)
        for i in range(len(self.kinds)):
            argv, env, wd = self.argv_env(i)
            if self.kinds[i] == "px4":
                for stale in (f"/tmp/px4-sock-{self.res[i].k}",):
                    if os.path.exists(stale):  # left by a crashed run; the reservation says it is not live
                        os.unlink(stale)
            self.children.append(self.sup.start(f"ap{i}", argv, env=env, cwd=wd))
        px4 = [r.k for r in self.res if r.kind == "px4"]
        if px4 and self.px4_rtk:
            self.gnss = self.sup.start("gnss", child_argv("px4-gnss", *[f"--instance={k}" for k in px4]),
                                       ready=PX4_GNSS_READY, ready_timeout=15.0)

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Until every ArduCopter listens on its SERIAL0 and SERIAL1 ports (read from
        /proc/net/tcp, without taking the one client slot each serial has); PX4's UDP links need
        no wait. ChildError if an instance exits or does not listen in time."""
        import time

        want = {(i, 5760 + 10 * r.k) for i, r in enumerate(self.res) if r.kind == "ardupilot"}
        want |= {(i, 5762 + 10 * r.k) for i, r in enumerate(self.res) if r.kind == "ardupilot"}
        deadline = time.monotonic() + timeout_s
        while want:
            listening = _listening_tcp_ports()
            want = {(i, p) for i, p in want if p not in listening}
            for i, _ in want:
                c = self.children[i]
                if c.poll() is not None:
                    raise procs.ChildError(c.name, f"exited with code {c.poll()} at start-up", c.tail())
            if want and time.monotonic() > deadline:
                i, p = min(want)
                raise procs.ChildError(f"ap{i}", f"not listening on TCP {p} after {timeout_s:g} s", self.children[i].tail())
            time.sleep(0.1)

    def alive(self, i: int) -> bool:
        return i < len(self.children) and self.children[i].poll() is None

    def close(self) -> None:
        """Stop every instance (SIGINT, SIGTERM, SIGKILL to its process group) and release the
        instance numbers. Idempotent; the supervisor's own stop_all would stop them too."""
        try:
            alive = [c for c in self.children + ([self.gnss] if self.gnss else []) if c.poll() is None]
            if alive:
                self.sup.stop(alive, grace=5.0)
        finally:
            for r in self.res:
                r.release()
            if any(k == "px4" for k in self.kinds):
                for r in self.res:
                    if r.kind == "px4":
                        for p in (f"/tmp/px4-sock-{r.k}",):
                            try:
                                os.unlink(p)
                            except OSError:
                                pass


def px4_root(run_dir: Path, binary: Path) -> Path:
    """A PX4 tree the startup script can run from: bin/px4 and, beside it, its px4-<module>
    commands as symlinks to px4 (a copied build may hold them as small files naming the target,
    which the shell cannot execute), and etc/. Made once in <run_dir>/px4root."""
    root = Path(run_dir) / "px4root"
    if (root / "bin" / "px4").exists():
        return root
    (root / "bin").mkdir(parents=True, exist_ok=True)
    (root / "bin" / "px4").symlink_to(binary.resolve())
    for f in sorted(binary.parent.iterdir()):
        if not f.name.startswith("px4-"):
            continue
        link = root / "bin" / f.name
        # a symlink to px4 (or a file that only names it) -> a symlink to px4; scripts as they are
        small = not f.is_symlink() and f.stat().st_size < 64 and f.read_bytes().strip() == b"px4"
        link.symlink_to("px4" if f.is_symlink() or small else f.resolve())
    (root / "etc").symlink_to((binary.parent.parent / "etc").resolve())
    return root


def _listening_tcp_ports() -> set[int]:
    """Local TCP ports in LISTEN state on this host (IPv4, /proc/net/tcp)."""
    out = set()
    try:
        with open("/proc/net/tcp") as f:
            next(f)
            for line in f:
                parts = line.split()
                if len(parts) > 3 and parts[3] == "0A":
                    out.add(int(parts[1].rsplit(":", 1)[1], 16))
    except OSError:
        pass
    return out


def cpu_seconds(pid: int) -> float:
    """utime + stime of a live process (/proc), NaN if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan

