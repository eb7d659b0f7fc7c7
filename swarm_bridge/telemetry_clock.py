"""Time and pose bookkeeping of the ground-station sensors: `BootClock` (an autopilot's time_boot_ms
-> bus time) and `PoseTracks` (every vehicle's recent positions and attitudes, sampled at a time).
"""

from __future__ import annotations

import collections
import math

import numpy as np

from controllers import tracks
from controllers.so3_rows import I3, quat_to_rows


OFFSET_WINDOW_S = 5.0  # s of receipts over which the boot-clock offset is the minimum
_REBOOT_JUMP_S = 1.0  # time_boot_ms going back by more than this: the autopilot rebooted
class BootClock:
    """Maps a vehicle's time_boot_ms to bus time: t_bus = boot_ms / 1000 + offset, offset the
    least t_recv - boot_ms / 1000 of the receipts in the last `window` bus seconds (the least
    delayed sample bounds the offset from above; the window follows clock drift)."""

    def __init__(self, window: float = OFFSET_WINDOW_S) -> None:
        self.window = float(window)
        self._d: collections.deque = collections.deque()  # (t_recv, offset) with increasing offsets
        self._last_boot_s = -math.inf
        self.resets = 0

    def update(self, boot_ms: int, t_recv: float) -> None:
        b = boot_ms / 1000.0
        if b < self._last_boot_s - _REBOOT_JUMP_S:
            self._d.clear()  # rebooted: a new boot clock
            self.resets += 1
        self._last_boot_s = b
        off = t_recv - b
        d = self._d
        while d and d[-1][1] >= off:  # monotonic deque: the front is the window's minimum
            d.pop()
        d.append((t_recv, off))
        while d[0][0] < t_recv - self.window:
            d.popleft()

    @property
    def ready(self) -> bool:
        return bool(self._d)

    def to_bus(self, boot_ms: int) -> float:
        return boot_ms / 1000.0 + self._d[0][1]


class PoseTracks:
    """The last L timestamped position and attitude samples of n vehicles, in the shared frame.

    Per vehicle i, ascending in time: positions at ts_p[i] (bus s) with p (m NED) and v (m/s
    NED); attitudes at ts_q[i] with q (w, x, y, z body FRD -> shared NED) and w (rad/s body FRD).
    Held as Python lists of float tuples (sampled a vehicle at a time, controllers.tracks
    bracket_one/slerp_one/extrapolate_q_one); `arrays()` gives the (n, L) layout of
    controllers.tracks.bracket. A sample not newer than the newest is dropped (counted)."""

    def __init__(self, n: int, L: int = 32) -> None:
        self.n, self.L = n, L
        self.ts_p: list[list[float]] = [[] for _ in range(n)]
        self.pv: list[list[tuple]] = [[] for _ in range(n)]  # (p (3,), v (3,)) per sample
        self.ts_q: list[list[float]] = [[] for _ in range(n)]
        self.qw: list[list[tuple]] = [[] for _ in range(n)]  # (q (4,), w (3,)) per sample
        self.out_of_order = np.zeros(n, dtype=np.int64)

    def _push(self, ts: list, vals: list, i: int, t: float, value: tuple) -> None:
        if ts and not t > ts[-1]:
            self.out_of_order[i] += 1
            return
        ts.append(t)
        vals.append(value)
        if len(ts) > self.L:
            del ts[0], vals[0]

    def push_position(self, i: int, t: float, p_ned, v_ned) -> None:
        self._push(self.ts_p[i], self.pv[i], i, float(t),
                   (tuple(float(c) for c in p_ned), tuple(float(c) for c in v_ned)))

    def push_attitude(self, i: int, t: float, q, w_body) -> None:
        self._push(self.ts_q[i], self.qw[i], i, float(t),
                   (tuple(float(c) for c in q), tuple(float(c) for c in w_body)))

    def newest(self) -> np.ndarray:
        """(n,) bus time of each vehicle's older of (newest position, newest attitude) (-inf: none)."""
        return np.array([min(tp[-1] if tp else -math.inf, tq[-1] if tq else -math.inf)
                         for tp, tq in zip(self.ts_p, self.ts_q)])

    def last(self, i: int) -> tuple[tuple, tuple, tuple, float]:
        """Vehicle i's newest (p, q, v) and the older of their two times (it has both)."""
        (p, v), (q, _w) = self.pv[i][-1], self.qw[i][-1]
        return p, q, v, min(self.ts_p[i][-1], self.ts_q[i][-1])

    def status_at(self, t_q: float, max_gap: float, max_extrapolation: float) -> list[int]:
        """(n,) status at t_q of every vehicle: the worse of its position's and attitude's."""
        b = tracks.bracket_one
        return [max(b(tp, t_q, max_gap, max_extrapolation)[2], b(tq, t_q, max_gap, max_extrapolation)[2])
                for tp, tq in zip(self.ts_p, self.ts_q)]

    def pose(self, i: int, t_q: float, max_gap: float, max_extrapolation: float):
        """Vehicle i at t_q -> (status, p (3,), q (4,) w >= 0, v (3,)) as float tuples; p, v = 0 and
        q = identity where unavailable (controllers.tracks: interpolated or extrapolated)."""
        kp, sp, st_p = tracks.bracket_one(self.ts_p[i], t_q, max_gap, max_extrapolation)
        kq, sq, st_q = tracks.bracket_one(self.ts_q[i], t_q, max_gap, max_extrapolation)
        st = max(st_p, st_q)
        if st == tracks.UNAVAILABLE:
            return st, _ZERO3, _QI, _ZERO3
        pv = self.pv[i]
        (p0x, p0y, p0z), v0 = pv[kp]
        v0x, v0y, v0z = v0
        if st_p == tracks.INTERPOLATED and kp + 1 < len(pv):
            (p1x, p1y, p1z), (v1x, v1y, v1z) = pv[kp + 1]
            p = (p0x + sp * (p1x - p0x), p0y + sp * (p1y - p0y), p0z + sp * (p1z - p0z))
            v = (v0x + sp * (v1x - v0x), v0y + sp * (v1y - v0y), v0z + sp * (v1z - v0z))
        elif st_p == tracks.INTERPOLATED:  # at the newest sample
            p, v = pv[kp][0], v0
        else:
            p, v = (p0x + v0x * sp, p0y + v0y * sp, p0z + v0z * sp), v0
        qw = self.qw[i]
        q0, w0 = qw[kq]
        if st_q == tracks.INTERPOLATED:
            q = tracks.slerp_one(q0, qw[kq + 1][0], sq) if kq + 1 < len(qw) else q0
        else:
            q = tracks.extrapolate_q_one(q0, w0, sq)
        if q[0] < 0:
            q = (-q[0], -q[1], -q[2], -q[3])
        return st, p, q, v

    def at(self, t_q, max_gap: float, max_extrapolation: float, rows=None):
        """Poses at t_q (scalar or (n,)): -> (p (n, 3), R (n, 3, 3), q (n, 4), v (n, 3), status (n,)),
        status the worse of the position's and the attitude's (controllers.tracks). Poses are
        computed for the vehicles `rows` (None: all; status always for all); the others, and the
        unavailable ones, get p = v = 0, q = identity, R = I."""
        n = self.n
        t = [float(t_q)] * n if np.ndim(t_q) == 0 else [float(x) for x in np.asarray(t_q, float)]
        if rows is None:
            rows = range(n)
        status = self.status_at(t[0], max_gap, max_extrapolation) if np.ndim(t_q) == 0 else \
            [self.pose(i, t[i], max_gap, max_extrapolation)[0] for i in range(n)]
        P, Q, V = [_ZERO3] * n, [_QI] * n, [_ZERO3] * n
        Rs = [I3] * n
        for i in rows:
            if status[i] != tracks.UNAVAILABLE:
                _, P[i], Q[i], V[i] = self.pose(i, t[i], max_gap, max_extrapolation)
                Rs[i] = quat_to_rows(Q[i])
        return (np.array(P, dtype=float).reshape(n, 3), np.array(Rs, dtype=float).reshape(n, 3, 3),
                np.array(Q, dtype=float).reshape(n, 4), np.array(V, dtype=float).reshape(n, 3),
                np.array(status, dtype=np.int64))

    def arrays(self):
        """The tracks as (n, L) arrays, oldest slots empty (-inf) at the front: -> (ts_p, p (n, L, 3),
        v, ts_q, q (n, L, 4), w (n, L, 3)); empty slots p = v = w = 0, q = identity."""
        n, L = self.n, self.L
        ts_p, ts_q = np.full((n, L), -np.inf), np.full((n, L), -np.inf)
        p, v, w = np.zeros((n, L, 3)), np.zeros((n, L, 3)), np.zeros((n, L, 3))
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, L, 1))
        for i in range(n):
            m = len(self.ts_p[i])
            if m:
                ts_p[i, L - m:] = self.ts_p[i]
                p[i, L - m:] = [a for a, _ in self.pv[i]]
                v[i, L - m:] = [b for _, b in self.pv[i]]
            m = len(self.ts_q[i])
            if m:
                ts_q[i, L - m:] = self.ts_q[i]
                q[i, L - m:] = [a for a, _ in self.qw[i]]
                w[i, L - m:] = [b for _, b in self.qw[i]]
        return ts_p, p, v, ts_q, q, w


_ZERO3 = (0.0, 0.0, 0.0)
_QI = (1.0, 0.0, 0.0, 0.0)
