"""The sensor model on the bus: per-agent Camera / Range messages from poses.

`SensorModel` wraps the pure measurement model (controllers/measurement.py: geometry, field of
view, max range, noise, dropout, exposure attitude) with what both publishers need: the
observed pairs of a scenario sliced per observer, a seeded RNG, counters, and the messages
(`sample`: Camera / Range objects; `sample_wire`: the same bytes, built for all agents at once).
Used by the stub's truth sensors (sitl/sensors.py) and the ground station's telemetry sensors
(swarm_bridge/sensors.py), so both publish the same model in the same wire layout.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from controllers import measurement
from controllers.measurement import exposure_quats, sensor_pairs
from controllers.so3_rows import rows_to_quat

from .measurements import CAMERA_PAIR_BYTES, MEAS_BODY, MEAS_PREFIX, RANGE_PAIR_BYTES, T_WALL
from .schema import MAGIC, SCHEMA_VERSION, Camera, MsgType, Range

__all__ = ["SensorModel", "CameraGrid", "T_WALL"]

_PREFIX, _T_WALL = MEAS_PREFIX, T_WALL
_Q4 = struct.Struct("<4d")
_PAIR_BYTES = {MsgType.CAMERA: CAMERA_PAIR_BYTES, MsgType.RANGE: RANGE_PAIR_BYTES}


class SensorModel:
    """Stateless-per-call camera/range model for all vehicles (only the RNG advances).

    `sample(t_sim, p_ned, R_ned_body)` -> (cameras, ranges): one Camera and one Range message
    per agent (entries possibly empty), seq set by the caller. Vectorized over all pairs.
    """

    def __init__(self, scenario, seed: int = 0) -> None:
        s = scenario.sensors
        self.n = scenario.n
        self.pairs = sensor_pairs(scenario.bearing_edges, scenario.distance_edges)
        self.i, self.j = self.pairs[:, 0], self.pairs[:, 1]
        self.spec = measurement.SensorSpec.from_config(s)
        self.sigma_rad, self.sigma_m = self.spec.sigma_rad, self.spec.sigma_m
        self.rng = np.random.default_rng(seed)
        # pairs are sorted by observer: agent a's pairs are the slice bounds[a]:bounds[a + 1]
        self.bounds = np.searchsorted(self.i, np.arange(self.n + 1))
        self.counts = {"samples": 0, "camera_out_of_view": 0, "out_of_range": 0, "camera_dropped": 0, "range_dropped": 0}
        self._std_b = _T_WALL.pack(float(self.sigma_rad))  # one f64 of every Camera std column
        self._std_r = _T_WALL.pack(float(self.sigma_m))
        # the pairs and each observer's slice of them as ints (the float path)
        self._i_list, self._j_list, self._bounds_list = self.i.tolist(), self.j.tolist(), self.bounds.tolist()

    def pairs_of(self, agents: np.ndarray) -> np.ndarray:
        """Indices of the pairs observed by `agents` (sorted ids), in pair order. -> (P',) int"""
        b = self.bounds
        return np.concatenate([np.arange(b[a], b[a + 1]) for a in agents]) if len(agents) else np.zeros(0, np.intp)

    def measure(self, p_ned: np.ndarray, R_ned_body: np.ndarray, idx: np.ndarray | None = None,
                pair_ok: np.ndarray | None = None):
        """Noisy bearings and ranges for every pair (or the pairs `idx`) and the masks of what is
        delivered (controllers.measurement.measure; the counts advance here). `pair_ok` (P,) bool:
        pairs that may be reported at all (both poses known: the ground station's fresh vehicles);
        the others draw their random numbers too (the sequence does not depend on staleness).

        -> (b_body (P, 3), r_m (P,), camera_ok (P,) bool, range_ok (P,) bool)
        """
        ii, jj = (self.i, self.j) if idx is None else (self.i[idx], self.j[idx])
        b, r_meas, cam_ok, rng_ok, in_range, in_view = measurement.measure(p_ned, R_ned_body, ii, jj, self.spec, self.rng)
        P = len(ii)
        c = self.counts
        c["samples"] += 1
        if pair_ok is not None:
            c["stale_pairs"] = c.get("stale_pairs", 0) + int(P - np.count_nonzero(pair_ok))
            in_range = in_range & pair_ok
            cam_ok &= pair_ok
            rng_ok &= pair_ok
            P = int(np.count_nonzero(pair_ok))
        c["out_of_range"] += int(P - np.count_nonzero(in_range))
        c["camera_out_of_view"] += int(np.count_nonzero(in_range & ~in_view))
        c["camera_dropped"] += int(np.count_nonzero(in_range & in_view & ~cam_ok))
        c["range_dropped"] += int(np.count_nonzero(in_range & ~rng_ok))
        return b, r_meas, cam_ok, rng_ok

    def sample_wire(self, t_sim: float, p_ned: np.ndarray, R_ned_body: np.ndarray, seq=0,
                    agents: np.ndarray | None = None, valid: np.ndarray | None = None):
        """The same sample as `sample` (same draws, same counts) as wire payloads, built for all
        agents (or the sorted ids `agents`, seq then one per agent) at once: -> (cams, rngs), per
        agent a pair (prefix, columns) of bytes; the payload of agent a's Camera with
        t_wall_pub = T is prefix + pack("<d", T) + columns, byte for byte Camera(...).encode() of
        `sample` (tests/test_sensors.py checks it). `valid` (n,) bool: vehicles whose pose is
        known (stale ones are nobody's entries); observers should be valid ones."""
        if agents is None:
            agents, idx = range(self.n), None
            sub_bounds = self.bounds
        else:
            idx = self.pairs_of(agents)
            sub_bounds = np.concatenate(([0], np.cumsum(self.bounds[np.asarray(agents) + 1] - self.bounds[agents])))
        seqs = [seq] * len(agents) if np.isscalar(seq) else list(seq)
        R_ned_body = np.asarray(R_ned_body, dtype=float)
        jj = self.j if idx is None else self.j[idx]
        pair_ok = None
        if valid is not None:
            ii = self.i if idx is None else self.i[idx]
            pair_ok = np.asarray(valid, bool)[ii] & np.asarray(valid, bool)[jj]
        b, r, cam_ok, rng_ok = self.measure(np.asarray(p_ned, dtype=float), R_ned_body, idx, pair_ok)
        q = exposure_quats(R_ned_body if idx is None else R_ned_body[np.asarray(agents)]).tobytes()
        ext = [q[32 * m:32 * m + 32] for m in range(len(agents))]
        return (self._wire(MsgType.CAMERA, agents, seqs, t_sim, cam_ok, b, 3, self._std_b, jj, sub_bounds, ext),
                self._wire(MsgType.RANGE, agents, seqs, t_sim, rng_ok, r, 1, self._std_r, jj, sub_bounds))

    def sample_wire_floats(self, t_sim: float, p_ned, R_ned_body, seqs: list, agents: list, valid):
        """`sample_wire` (agents given, `valid` given) in Python floats, for a few observers at a
        time: the same draws, counts and payloads (bearings, ranges and attitudes equal to round-
        off; tests/test_pose_tracks_floats.py). p_ned[i] (3,) and R_ned_body[i] (3 x 3 nested)
        indexable by vehicle id (only the observers' and their observed vehicles' are read);
        agents sorted ids, seqs one per agent; valid[i] bool."""
        b, i_all, j_all = self._bounds_list, self._i_list, self._j_list
        ii, jj, ends = [], [], []
        for a in agents:
            ii += i_all[b[a]:b[a + 1]]
            jj += j_all[b[a]:b[a + 1]]
            ends.append(len(ii))
        bs, rs, cam_ok, rng_ok, in_range, in_view = measurement.measure_floats(p_ned, R_ned_body, ii, jj, self.spec, self.rng)
        pair_ok = [bool(valid[i]) and bool(valid[j]) for i, j in zip(ii, jj)]
        P, P_ok = len(ii), sum(pair_ok)
        c = self.counts
        c["samples"] += 1
        c["stale_pairs"] = c.get("stale_pairs", 0) + P - P_ok
        in_range = [x and ok for x, ok in zip(in_range, pair_ok)]
        cam_ok = [x and ok for x, ok in zip(cam_ok, pair_ok)]
        rng_ok = [x and ok for x, ok in zip(rng_ok, pair_ok)]
        c["out_of_range"] += P_ok - sum(in_range)
        c["camera_out_of_view"] += sum(r and not v for r, v in zip(in_range, in_view))
        c["camera_dropped"] += sum(r and v and not k for r, v, k in zip(in_range, in_view, cam_ok))
        c["range_dropped"] += sum(r and not k for r, k in zip(in_range, rng_ok))
        cams, rngs = [], []
        pack, lo = _PREFIX.pack, 0
        for m, a in enumerate(agents):
            hi = ends[m]
            w, x, y, z = rows_to_quat(R_ned_body[a])
            s = math.sqrt(w * w + x * x + y * y + z * z)  # exposure_quats: exactly unit in f64
            tail = _Q4.pack(w / s, x / s, y / s, z / s)
            kc = [k for k in range(lo, hi) if cam_ok[k]]
            vals = struct.pack(f"<{3 * len(kc)}d", *(v for k in kc for v in bs[k]))
            ids = struct.pack(f"<{len(kc)}H", *(jj[k] for k in kc))
            cams.append((pack(MAGIC, SCHEMA_VERSION, MsgType.CAMERA, MEAS_BODY + CAMERA_PAIR_BYTES * len(kc) + len(tail),
                              int(a), len(kc), seqs[m], t_sim), b"".join((vals, self._std_b * len(kc), ids, tail))))
            kr = [k for k in range(lo, hi) if rng_ok[k]]
            vals = struct.pack(f"<{len(kr)}d", *(rs[k] for k in kr))
            ids = struct.pack(f"<{len(kr)}H", *(jj[k] for k in kr))
            rngs.append((pack(MAGIC, SCHEMA_VERSION, MsgType.RANGE, MEAS_BODY + RANGE_PAIR_BYTES * len(kr), int(a), len(kr),
                              seqs[m], t_sim), b"".join((vals, self._std_r * len(kr), ids))))
            lo = hi
        return cams, rngs

    def _wire(self, msg_type: int, agents, seqs: list, t_sim: float, ok: np.ndarray, values: np.ndarray, width: int,
              std_bytes: bytes, jj: np.ndarray, bounds: np.ndarray, ext: list[bytes] | None = None) -> list[tuple[bytes, bytes]]:
        """Per agent of `agents` (prefix, columns) of the pairs in `ok` (P,): values (P, width)
        f64 rows, std (one f64 repeated), ids u16 (jj (P,) observed ids; agents[m]'s pairs are
        bounds[m]:bounds[m + 1]), then ext[m] (the Camera's exposure attitude). Pairs are sorted
        by observer, so each agent's kept pairs are one contiguous run of the kept arrays: slices
        of three byte strings per agent."""
        kept = np.flatnonzero(ok)
        vals = np.ascontiguousarray(values[kept], dtype=np.float64).tobytes()
        ids = jj[kept].astype("<u2").tobytes()
        # kept pairs before each agent's first pair: agent m's run is off[m]:off[m + 1]
        off = np.concatenate(([0], np.cumsum(ok, dtype=np.int64)))[bounds].tolist()
        vw = 8 * width
        per_pair = _PAIR_BYTES[msg_type]
        pack = _PREFIX.pack
        out = []
        for m, a in enumerate(agents):
            lo, hi = off[m], off[m + 1]
            k = hi - lo
            tail = ext[m] if ext is not None else b""
            out.append((pack(MAGIC, SCHEMA_VERSION, msg_type, MEAS_BODY + per_pair * k + len(tail), int(a), k, seqs[m], t_sim),
                        b"".join((vals[vw * lo:vw * hi], std_bytes * k, ids[2 * lo:2 * hi], tail))))
        return out

    def sample(self, t_sim: float, p_ned: np.ndarray, R_ned_body: np.ndarray, seq: int = 0):
        """Camera and Range messages (t_wall_pub = 0, set at publish) for every agent."""
        R_ned_body = np.asarray(R_ned_body, dtype=float)
        b, r, cam_ok, rng_ok = self.measure(np.asarray(p_ned, dtype=float), R_ned_body)
        q = exposure_quats(R_ned_body)
        std_b, std_r = self.sigma_rad, self.sigma_m
        cams, rngs = [], []
        bounds = self.bounds
        for a in range(self.n):  # one message per agent: building messages, not math
            lo, hi = bounds[a], bounds[a + 1]
            j = self.j[lo:hi]
            mc, mr = cam_ok[lo:hi], rng_ok[lo:hi]
            jc, jr = j[mc], j[mr]
            cams.append(Camera(a, seq, t_sim, 0.0, jc, b[lo:hi][mc], np.full(len(jc), std_b), q[a]))
            rngs.append(Range(a, seq, t_sim, 0.0, jr, r[lo:hi][mr], np.full(len(jr), std_r)))
        return cams, rngs




class CameraGrid:
    """Each agent's exposure grid: agent a exposes at t0 + phase_a + k / rate_hz, phase_a =
    g(a) / G / rate_hz with `stagger` (free-running cameras spread over a period), else 0
    (synchronized shutters). g(a) = a // group, G = ceil(n / group): with group > 1 the cameras of
    each `group` consecutive vehicles share a shutter (the vehicles whose agents one process hosts,
    so that process wakes once per exposure for all of them); group 1: every camera its own phase. `start(t0)`, then per loop `due(t)` (agents whose next exposure is
    at or before t), `points(due)` (those exposure times) and `advance(due, t)` (past t; grid
    points skipped because t jumped several are counted in `missed`). `seq` (n,): exposures taken."""

    def __init__(self, n: int, rate_hz: float, stagger: bool = True, group: int = 1) -> None:
        self.n = int(n)
        self.period = 1.0 / float(rate_hz)
        group = max(1, int(group))
        n_groups = -(-self.n // group)
        self.phase = (np.arange(self.n) // group / n_groups * self.period) if stagger else np.zeros(self.n)
        self.t0: float | None = None
        self.next_a = np.zeros(self.n)  # (n,) time of each agent's next exposure
        self.k = np.zeros(self.n, dtype=np.int64)  # (n,) grid index of that exposure
        self.seq = np.zeros(self.n, dtype=np.int64)  # (n,) exposures taken (the messages' seq)
        self.next: float | None = None  # the earliest next exposure of any agent
        self.missed = 0

    def start(self, t0: float) -> None:
        self.t0 = t0
        self.next_a = t0 + self.phase
        self.next = float(self.next_a.min())

    def due(self, t: float) -> np.ndarray:
        """Sorted ids of the agents due at t (grid points are sums of floats: t at a point counts)."""
        return np.flatnonzero(t >= self.next_a - 1e-9)

    def points(self, due: np.ndarray) -> np.ndarray:
        return self.next_a[due]

    def advance(self, due: np.ndarray, t: float) -> None:
        k_next = np.floor((t - self.t0 - self.phase[due]) / self.period + 1e-9).astype(np.int64) + 1
        self.missed += int(np.maximum(0, k_next - self.k[due] - 1).sum())
        self.k[due] = k_next
        self.next_a[due] = self.t0 + self.phase[due] + k_next * self.period
        self.seq[due] += 1
        self.next = float(self.next_a.min())
