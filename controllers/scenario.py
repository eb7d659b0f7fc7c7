"""Scenario files (TOML): the user-facing contract for a formation, its start, control and sensors.

A scenario holds configuration only; the math lives in `graph`, `laws`, `simulator`.
Frames: positions are local NED metres; attitudes are quaternions w, x, y, z (body FRD -> NED).

Layout (unknown keys are errors, every section optional except `[formation]`):

    name = "cube8"
    description = "..."
    [formation]
    positions = [[x, y, z], ...]          # n x 3, target configuration, NED metres
    attitudes = [[w, x, y, z], ...]       # optional, n x 4, default identity
    bearing_edges = [[i, j], ...]         # i measures j, 0-based
    distance_edges = [[i, j], ...]        # optional
    [initial]                             # explicit ...
    positions = [[...]]; attitudes = [[...]]
    [initial]                             # ... or a perturbation of the target
    seed = 1; position_noise = 0.5; attitude_noise_deg = 20.0; scale = 1.5
    [control]  law, k_bearing, k_distance, max_speed, max_rate, rate_hz, share_rate_hz, state_rate_hz
    [sensors]  bearing_noise_deg, range_noise_m, fov_deg, max_range_m, dropout, rate_hz, latency_s, stagger
    [safety]   min_separation_m, geofence_min, geofence_max, stale_after_s
    [sim]      duration, dt, tolerance, allow_agent_loss
    [mission]  takeoff, takeoff_altitude_m, quorum, land_at_end, tolerance,
               preflight_timeout_s, takeoff_timeout_s, wait_timeout_s, land_timeout_s
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from . import so3

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from .law_registry import LAW_SPECS

__all__ = ["Scenario", "ScenarioError", "load_scenario", "builtin_names", "LAWS", "MAX_AGENTS", "POSITION_LIMIT_M", "LIMITS"]

LAWS = LAW_SPECS  # the law names (controllers/law_registry.py)

# One MAVLink system id per vehicle (1..254; 255 is the usual ground station): a scenario larger
# than this cannot be flown by one SITL or one fleet, so it is refused where it enters.
MAX_AGENTS = 254
# Positions are local NED metres about one origin (flat earth): beyond 100 km the flat-earth
# WGS84 conversion and float32 telemetry stop meaning anything, so coordinates are bounded.
POSITION_LIMIT_M = 1.0e5


class ScenarioError(ValueError):
    """A scenario file is malformed. str(err) is one line: `<file>: <key>: <problem>`."""


@dataclass(frozen=True)
class ControlConfig:
    law: str = "gradient"
    k_bearing: float = 1.0
    k_distance: float = 1.0
    max_speed: float = 2.0  # m/s, applied to |v_body|
    max_rate: float = 1.0  # rad/s, applied to |w_body|
    rate_hz: float = 50.0  # controller loop rate
    # what each agent puts on the bus per sim second: its Share (the head-term data its
    # out-neighbours need; at most one per new camera message: the default 30 shares every
    # message of a 30 Hz camera) and its State (for the monitor and the recording). Every message
    # costs each receiver ~60 us of CPU, so these set the swarm size; a lower share rate delays
    # the neighbours' head terms by up to one share period.
    share_rate_hz: float = 30.0
    state_rate_hz: float = 10.0


@dataclass(frozen=True)
class SensorConfig:
    bearing_noise_deg: float = 0.0  # angular std of each bearing
    range_noise_m: float = 0.0  # std of each range
    fov_deg: float = 360.0  # full cone angle of the camera about body +x; 360 = omnidirectional
    max_range_m: float = math.inf
    dropout: float = 0.0  # probability a single measurement is missing
    rate_hz: float = 30.0  # camera/range publish rate
    latency_s: float = 0.0  # measurement delivery latency
    # true (default): free-running cameras, agent a samples at t0 + (k + a / n) / rate_hz, spread
    # over a period as independent cameras are (the agents' ticks do not coincide: lower latency
    # on few cores). false: synchronized shutters, every camera at the same instant.
    stagger: bool = True


@dataclass(frozen=True)
class SafetyConfig:
    min_separation_m: float = 0.0  # no closing velocity toward a neighbour nearer than this
    geofence_min: tuple[float, float, float] | None = None  # NED box, metres
    geofence_max: tuple[float, float, float] | None = None
    stale_after_s: float | None = None  # measurements older than this -> hold (default 5 periods)


@dataclass(frozen=True)
class SimConfig:
    duration: float = 60.0  # s
    dt: float = 0.005  # s
    tolerance: float = 1e-3  # convergence threshold on max_edges |b - b*|
    allow_agent_loss: bool = False  # rehearse: an agent process dying does not fail the run


@dataclass(frozen=True)
class MissionConfig:
    """A whole flight (swarm_bridge.flight): what the agents do around the formation.

    takeoff false (default): the vehicles start in the air at their [initial] poses and
    formation control starts at once (a rehearsal with the stub). true: each vehicle starts on
    the ground at its home and flies preflight -> arm -> take off -> wait for the swarm ->
    formation -> land. takeoff_altitude_m: metres above home for every vehicle (None: each
    vehicle's own start altitude, -z of its [initial] position). quorum: airborne, reporting
    vehicles needed before formation control starts (None: all n); the monitor's rows start
    with them, and convergence is judged on the vehicles that fly (a failed or lost one leaves
    the metrics: docs/flying.md, Quorum). land_at_end: land and
    confirm disarmed when the agent is stopped (false: hold). tolerance: the convergence
    threshold on max |b - b*| for flights of real autopilots, whose position loops hold to a
    centimetre or two (a 2 m bearing is then good to ~0.01; [sim] tolerance is the stub's).
    Timeouts (wall s) per phase: a vehicle that overruns one lands (or stays on the ground).
    """

    takeoff: bool = False
    takeoff_altitude_m: float | None = None
    quorum: int | None = None
    land_at_end: bool = True
    tolerance: float = 0.01
    preflight_timeout_s: float = 120.0
    takeoff_timeout_s: float = 60.0
    wait_timeout_s: float = 90.0
    land_timeout_s: float = 90.0


@dataclass(frozen=True)
class Scenario:
    """A parsed, validated scenario.

    p_target: (n, 3) target positions, NED. R_target: (n, 3, 3) target attitudes body->NED.
    bearing_edges: (m, 2) int, i measures j. distance_edges: (k, 2) int.
    bearing_targets: (m, 3) b*_ij = R*_i^T (p*_i - p*_j) / |p*_i - p*_j|, body frame of i.
    distance_targets: (k,) d*_ij = |p*_i - p*_j| in metres.
    """

    name: str
    description: str
    source: str
    p_target: np.ndarray
    R_target: np.ndarray
    bearing_edges: np.ndarray
    distance_edges: np.ndarray
    initial_positions: np.ndarray | None
    initial_attitudes: np.ndarray | None
    initial_seed: int = 0
    position_noise: float = 0.0
    attitude_noise_deg: float = 0.0
    initial_scale: float = 1.0
    control: ControlConfig = field(default_factory=ControlConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)

    @property
    def n(self) -> int:
        return int(self.p_target.shape[0])

    @property
    def bearing_targets(self) -> np.ndarray:
        i, j = self.bearing_edges[:, 0], self.bearing_edges[:, 1]
        u_world = self.p_target[i] - self.p_target[j]
        pbar = u_world / np.linalg.norm(u_world, axis=1, keepdims=True)
        return np.einsum("mba,mb->ma", self.R_target[i], pbar)  # R_i^T pbar

    @property
    def distance_targets(self) -> np.ndarray:
        if len(self.distance_edges) == 0:
            return np.zeros(0)
        i, j = self.distance_edges[:, 0], self.distance_edges[:, 1]
        return np.linalg.norm(self.p_target[i] - self.p_target[j], axis=1)

    def initial_state(self, run: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Initial (p (n,3) NED, R (n,3,3) body->NED) for one run; run 0 uses `seed` itself."""
        p, R = self.initial_states(1, first_run=run)
        return p[0], R[0]

    def initial_states(self, runs: int, first_run: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Initial states for `runs` runs: p (runs, n, 3), R (runs, n, 3, 3).

        Explicit initial poses are repeated; a perturbation draws run r from
        `default_rng([seed, first_run + r])`: p = c + scale (p* - c) + N(0, position_noise),
        R = R* exp(hat(N(0, attitude_noise))) (per-axis std, radians).
        """
        n = self.n
        if self.initial_positions is not None:
            p0 = np.broadcast_to(self.initial_positions, (runs, n, 3)).copy()
            R_init = self.initial_attitudes if self.initial_attitudes is not None else self.R_target
            R0 = np.broadcast_to(R_init, (runs, n, 3, 3)).copy()
            return p0, R0
        c = self.p_target.mean(axis=0)
        p0 = np.empty((runs, n, 3))
        R0 = np.empty((runs, n, 3, 3))
        sigma_att = math.radians(self.attitude_noise_deg)
        for r in range(runs):
            rng = np.random.default_rng([self.initial_seed, first_run + r])
            p0[r] = c + self.initial_scale * (self.p_target - c) + rng.normal(0.0, 1.0, (n, 3)) * self.position_noise
            R0[r] = self.R_target @ so3.exp(rng.normal(0.0, 1.0, (n, 3)) * sigma_att)
        return p0, R0

    def with_overrides(self, **changes: Any) -> "Scenario":
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------- loading and validation

_TOP_KEYS = {"name", "description", "formation", "initial", "control", "sensors", "safety", "sim", "mission"}
_FORMATION_KEYS = {"positions", "attitudes", "bearing_edges", "distance_edges"}
_INITIAL_KEYS = {"positions", "attitudes", "seed", "position_noise", "attitude_noise_deg", "scale"}


def builtin_names() -> list[str]:
    """Names of the scenarios shipped in `controllers/scenarios/`."""
    root = resources.files("controllers") / "scenarios"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name (`cube8`) or a TOML file by path.

    Raises ScenarioError with a one-line message naming the file, the key and the problem.
    """
    s = str(name_or_path)
    path = Path(s)
    if path.suffix == ".toml" or path.exists() or "/" in s:
        if not path.is_file():
            raise ScenarioError(f"{s}: file not found")
        source = str(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ScenarioError(f"{source}: cannot read: {e}") from None
    else:
        res = resources.files("controllers") / "scenarios" / f"{s}.toml"
        if not res.is_file():
            raise ScenarioError(f"{s}: no such built-in scenario (built-ins: {', '.join(builtin_names())})")
        source = f"<builtin {s}>"
        text = res.read_text()
    return parse_scenario(text, source)


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: TOML syntax error: {e}") from None
    return _from_dict(doc, source)


def _err(source: str, key: str, problem: str) -> ScenarioError:
    return ScenarioError(f"{source}: {key}: {problem}")


def _check_keys(source: str, section: str, got: dict, allowed: set[str]) -> None:
    unknown = sorted(set(got) - allowed)
    if unknown:
        where = f"{section}.{unknown[0]}" if section else unknown[0]
        raise _err(source, where, f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _table(source: str, doc: dict, key: str, required: bool = False) -> dict:
    if key not in doc:
        if required:
            raise _err(source, f"[{key}]", "missing section")
        return {}
    v = doc[key]
    if not isinstance(v, dict):
        raise _err(source, key, "must be a table")
    return v


def _array(source: str, key: str, value: Any, cols: int, dtype=float) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise _err(source, key, f"must be a list of [{', '.join(['number'] * cols)}] rows") from None
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, cols)
    if a.ndim != 2 or a.shape[1] != cols:
        raise _err(source, key, f"must have shape (N, {cols}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise _err(source, key, "contains NaN or infinite values")
    if dtype is int:
        if not np.all(a == np.round(a)):
            raise _err(source, key, "agent ids must be integers")
        return a.astype(np.int64)
    return a


def _positions(source: str, key: str, value: Any) -> np.ndarray:
    """An (N, 3) array of NED positions, every coordinate within +-POSITION_LIMIT_M."""
    a = _array(source, key, value, 3)
    if a.size and np.abs(a).max() > POSITION_LIMIT_M:
        raise _err(source, key, f"coordinates must be within +-{POSITION_LIMIT_M:g} m of the origin, "
                                f"got {np.abs(a).max():g}")
    return a


def _number(source: str, key: str, value: Any, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(source, key, f"must be a number, got {type(value).__name__}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise _err(source, key, "must be finite")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise _err(source, key, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi and not math.isinf(v):
        raise _err(source, key, f"must be <= {hi:g}, got {v:g}")
    return v


def _edges(source: str, key: str, value: Any, n: int) -> np.ndarray:
    e = _array(source, key, value, 2, dtype=int)
    for k, (i, j) in enumerate(e):
        if not (0 <= i < n and 0 <= j < n):
            raise _err(source, f"{key}[{k}]", f"agent id out of range 0..{n - 1}: [{i}, {j}]")
        if i == j:
            raise _err(source, f"{key}[{k}]", f"self-loop [{i}, {j}]")
    seen: dict[tuple[int, int], int] = {}
    for k, (i, j) in enumerate(e):
        if (int(i), int(j)) in seen:
            raise _err(source, f"{key}[{k}]", f"duplicate edge [{i}, {j}] (first at index {seen[(int(i), int(j))]})")
        seen[(int(i), int(j))] = k
    return e


def _quats(source: str, key: str, value: Any, n: int) -> np.ndarray:
    q = _array(source, key, value, 4)
    if q.shape[0] != n:
        raise _err(source, key, f"needs {n} rows (one per agent), got {q.shape[0]}")
    nrm = np.linalg.norm(q, axis=1)
    if np.any(nrm < 1e-9):
        raise _err(source, key, f"quaternion {int(np.argmin(nrm))} is zero")
    if np.any(np.abs(nrm - 1.0) > 1e-3):
        raise _err(source, key, f"quaternion {int(np.argmax(np.abs(nrm - 1)))} is not unit length (w, x, y, z)")
    return so3.quat_wxyz_to_matrix(q)


def _from_dict(doc: dict, source: str) -> Scenario:
    _check_keys(source, "", doc, _TOP_KEYS)
    name = doc.get("name", Path(source).stem if not source.startswith("<") else source.strip("<>").split()[-1])
    if not isinstance(name, str) or not name:
        raise _err(source, "name", "must be a non-empty string")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise _err(source, "description", "must be a string")

    f = _table(source, doc, "formation", required=True)
    _check_keys(source, "formation", f, _FORMATION_KEYS)
    for req in ("positions", "bearing_edges"):
        if req not in f:
            raise _err(source, f"formation.{req}", "missing")
    p_target = _positions(source, "formation.positions", f["positions"])
    n = p_target.shape[0]
    if n < 2:
        raise _err(source, "formation.positions", f"needs at least 2 agents, got {n}")
    if n > MAX_AGENTS:
        raise _err(source, "formation.positions", f"{n} agents, but MAVLink system ids allow at most {MAX_AGENTS}")
    R_target = _quats(source, "formation.attitudes", f["attitudes"], n) if "attitudes" in f else np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    be = _edges(source, "formation.bearing_edges", f["bearing_edges"], n)
    de = _edges(source, "formation.distance_edges", f.get("distance_edges", []), n)
    for key, e in (("formation.bearing_edges", be), ("formation.distance_edges", de)):
        if len(e):
            d = np.linalg.norm(p_target[e[:, 0]] - p_target[e[:, 1]], axis=1)
            k = int(np.argmin(d))
            if d[k] < 1e-9:
                raise _err(source, f"{key}[{k}]", f"agents {e[k, 0]} and {e[k, 1]} coincide in formation.positions")
    if len(be) == 0 and len(de) == 0:
        raise _err(source, "formation.bearing_edges", "the formation has no edges")

    ini = _table(source, doc, "initial")
    _check_keys(source, "initial", ini, _INITIAL_KEYS)
    p_init = R_init = None
    if "positions" in ini:
        clash = sorted({"seed", "position_noise", "attitude_noise_deg", "scale"} & set(ini))
        if clash:
            raise _err(source, f"initial.{clash[0]}", "give either explicit initial.positions or a perturbation, not both")
        p_init = _positions(source, "initial.positions", ini["positions"])
        if p_init.shape[0] != n:
            raise _err(source, "initial.positions", f"needs {n} rows (one per agent), got {p_init.shape[0]}")
        for key, e in (("formation.bearing_edges", be), ("formation.distance_edges", de)):
            if len(e):
                d = np.linalg.norm(p_init[e[:, 0]] - p_init[e[:, 1]], axis=1)
                k = int(np.argmin(d))
                if d[k] < 1e-9:
                    raise _err(source, "initial.positions", f"agents {e[k, 0]} and {e[k, 1]} coincide")
    if "attitudes" in ini:
        if p_init is None:
            raise _err(source, "initial.attitudes", "needs explicit initial.positions")
        R_init = _quats(source, "initial.attitudes", ini["attitudes"], n)
    seed = ini.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _err(source, "initial.seed", "must be a non-negative integer")
    pos_noise = _number(source, "initial.position_noise", ini.get("position_noise", 0.0), lo=0.0, hi=1000.0)
    att_noise = _number(source, "initial.attitude_noise_deg", ini.get("attitude_noise_deg", 0.0), lo=0.0, hi=180.0)
    scale = _number(source, "initial.scale", ini.get("scale", 1.0), lo=0.0, lo_open=True, hi=10.0)

    control = _dataclass_section(source, doc, "control", ControlConfig)
    if control.law not in LAWS:
        raise _err(source, "control.law", f"unknown law {control.law!r} (one of: {', '.join(LAWS)})")
    sensors = _dataclass_section(source, doc, "sensors", SensorConfig)
    safety = _dataclass_section(source, doc, "safety", SafetyConfig)
    sim = _dataclass_section(source, doc, "sim", SimConfig)
    mission = _mission_section(source, doc, n)
    return Scenario(
        name=name, description=description, source=source,
        p_target=p_target, R_target=R_target, bearing_edges=be, distance_edges=de,
        initial_positions=p_init, initial_attitudes=R_init, initial_seed=seed,
        position_noise=pos_noise, attitude_noise_deg=att_noise, initial_scale=scale,
        control=control, sensors=sensors, safety=safety, sim=sim, mission=mission,
    )


_BOOLS = frozenset({"stagger", "takeoff", "land_at_end", "allow_agent_loss"})

# (lo, lo_open, hi, allow_inf) per numeric field: physically sensible bounds for a drone swarm
# (speeds of a fast multirotor, rates of an aerobatic one, a day of simulated time), so nothing
# downstream (telemetry packing, array sizes, integer conversions) meets a value it cannot hold.
LIMITS: dict[str, tuple[float | None, bool, float | None, bool]] = {
    "k_bearing": (0.0, False, 1000.0, False), "k_distance": (0.0, False, 1000.0, False),
    "max_speed": (0.0, True, 100.0, False),  # m/s
    "max_rate": (0.0, True, 35.0, False),  # rad/s (2000 deg/s)
    "rate_hz": (0.0, True, 10000.0, False),
    "share_rate_hz": (0.0, True, 10000.0, False), "state_rate_hz": (0.0, True, 10000.0, False),
    "bearing_noise_deg": (0.0, False, 90.0, False), "range_noise_m": (0.0, False, 1000.0, False),
    "fov_deg": (0.0, True, 360.0, False),
    "max_range_m": (0.0, True, 2 * POSITION_LIMIT_M, True),  # inf: unlimited
    "dropout": (0.0, False, 1.0, False), "latency_s": (0.0, False, 10.0, False),
    "min_separation_m": (0.0, False, 1000.0, False), "stale_after_s": (0.0, True, 3600.0, False),
    "duration": (0.0, True, 86400.0, False), "dt": (1e-5, False, 1.0, False), "tolerance": (0.0, True, 2.0, False),
    "takeoff_altitude_m": (0.0, True, 1000.0, False), "preflight_timeout_s": (0.0, True, 3600.0, False),
    "takeoff_timeout_s": (0.0, True, 3600.0, False), "wait_timeout_s": (0.0, True, 3600.0, False),
    "land_timeout_s": (0.0, True, 3600.0, False),
}


def _mission_section(source: str, doc: dict, n: int) -> MissionConfig:
    """[mission]: quorum is an integer 1..n; everything else as the other sections."""
    t = dict(_table(source, doc, "mission"))
    quorum = t.pop("quorum", None)
    if quorum is not None and (isinstance(quorum, bool) or not isinstance(quorum, int) or not 1 <= quorum <= n):
        raise _err(source, "mission.quorum", f"must be an integer 1..{n} (vehicles airborne before formation control)")
    m = _dataclass_section(source, {"mission": t}, "mission", MissionConfig)
    return dataclasses.replace(m, quorum=quorum)


def _dataclass_section(source: str, doc: dict, section: str, cls):
    t = _table(source, doc, section)
    names = {f.name for f in dataclasses.fields(cls)}
    _check_keys(source, section, t, names)
    kwargs: dict[str, Any] = {}
    for k, v in t.items():
        key = f"{section}.{k}"
        if k == "law":
            if not isinstance(v, str):
                raise _err(source, key, "must be a string")
            kwargs[k] = v
        elif k in _BOOLS:
            if not isinstance(v, bool):
                raise _err(source, key, "must be true or false")
            kwargs[k] = v
        elif k in ("geofence_min", "geofence_max"):
            a = _positions(source, key, [v])
            kwargs[k] = tuple(float(x) for x in a[0])
        else:
            lo, lo_open, hi, allow_inf = LIMITS[k]
            kwargs[k] = _number(source, key, v, lo=lo, hi=hi, lo_open=lo_open, allow_inf=allow_inf)
    if section == "safety":
        gmin, gmax = kwargs.get("geofence_min"), kwargs.get("geofence_max")
        if (gmin is None) != (gmax is None):
            raise _err(source, "safety.geofence_min", "geofence_min and geofence_max go together")
        if gmin is not None and not all(a < b for a, b in zip(gmin, gmax)):
            raise _err(source, "safety.geofence_max", "must exceed geofence_min on every axis")
    return cls(**kwargs)
