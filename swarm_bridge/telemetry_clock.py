"""Time and pose bookkeeping of the ground-station sensors: `BootClock` (an autopilot's time_boot_ms
-> bus time) and `PoseTracks` (every vehicle's recent positions and attitudes, sampled at a time).
"""

from __future__ import annotations

import collections
import math

import numpy as np

from controllers import so3, tracks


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

    Positions: ts_p (n, L) bus s, p (n, L, 3) m NED, v (n, L, 3) m/s NED. Attitudes: ts_q (n, L),
    q (n, L, 4) w, x, y, z body FRD -> shared NED, w (n, L, 3) rad/s body FRD. Rows ascend in
    time; empty slots are -inf at the front. A sample older than the newest is dropped (counted)."""

    def __init__(self, n: int, L: int = 32) -> None:
        self.n, self.L = n, L
        self.ts_p = np.full((n, L), -np.inf)
        self.p = np.zeros((n, L, 3))
        self.v = np.zeros((n, L, 3))
        self.ts_q = np.full((n, L), -np.inf)
        self.q = np.tile([1.0, 0.0, 0.0, 0.0], (n, L, 1))
        self.w = np.zeros((n, L, 3))
        self.out_of_order = np.zeros(n, dtype=np.int64)

    @staticmethod
    def _push(ts, arrays, i, t, values) -> bool:
        if t <= ts[i, -1]:
            return False
        ts[i, :-1] = ts[i, 1:]
        ts[i, -1] = t
        for a, v in zip(arrays, values):
            a[i, :-1] = a[i, 1:]
            a[i, -1] = v
        return True

    def push_position(self, i: int, t: float, p_ned, v_ned) -> None:
        if not self._push(self.ts_p, (self.p, self.v), i, t, (p_ned, v_ned)):
            self.out_of_order[i] += 1

    def push_attitude(self, i: int, t: float, q, w_body) -> None:
        if not self._push(self.ts_q, (self.q, self.w), i, t, (q, w_body)):
            self.out_of_order[i] += 1

    def newest(self) -> np.ndarray:
        """(n,) bus time of each vehicle's older of (newest position, newest attitude)."""
        return np.minimum(self.ts_p[:, -1], self.ts_q[:, -1])

    def at(self, t_q, max_gap: float, max_extrapolation: float):
        """Poses at t_q (scalar or (n,)): -> (p (n, 3), R (n, 3, 3), q (n, 4), v (n, 3), status (n,)),
        status the worse of the position's and the attitude's (controllers.tracks)."""
        n = self.n
        rows = np.arange(n)
        kp, sp, st_p = tracks.bracket(self.ts_p, t_q, max_gap, max_extrapolation)
        kq, sq, st_q = tracks.bracket(self.ts_q, t_q, max_gap, max_extrapolation)
        k1p, k1q = np.minimum(kp + 1, self.L - 1), np.minimum(kq + 1, self.L - 1)
        ip, iq = st_p == tracks.INTERPOLATED, st_q == tracks.INTERPOLATED
        p0, v0 = self.p[rows, kp], self.v[rows, kp]
        p = np.where(ip[:, None], tracks.lerp(p0, self.p[rows, k1p], np.where(ip, sp, 0.0)),
                     p0 + v0 * np.where(ip, 0.0, sp)[:, None])
        v = np.where(ip[:, None], tracks.lerp(v0, self.v[rows, k1p], np.where(ip, sp, 0.0)), v0)
        q0 = self.q[rows, kq]
        q = np.where(iq[:, None], tracks.slerp(q0, self.q[rows, k1q], np.where(iq, sq, 0.0)),
                     tracks.extrapolate_q(q0, self.w[rows, kq], np.where(iq, 0.0, sq)))
        q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
        R = so3.quat_wxyz_to_matrix(q)
        return p, R, q, v, np.maximum(st_p, st_q)
