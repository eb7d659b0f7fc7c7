"""Vectorized kinematic world of n vehicles: the physics of the SITL, no networking.

Frames: world = local NED (metres), body = FRD. `R_ned_body` (n, 3, 3) maps body -> NED.

Airframes
- `rigid-body` (fully actuated, the seed's model), integrated at a fixed step dt:
      dR/dt = R hat(w_body)   ->  R_{k+1} = R_k exp(hat(w_body dt))        (controllers.so3.exp)
      dp/dt = v_ned = R v_body (or a NED velocity command)  ->  p_{k+1} = p_k + v_ned dt
  The velocity command is either NED (`cmd_v_body` False) or body FRD held in the body
  (`cmd_v_body` True: rotated by the current attitude every step). The angular command is body
  rates (`W_BODY`) or an earth-frame yaw rate psi_dot (`W_YAW_RATE`): w_body = R^T e_3 psi_dot.
- `multirotor`: follows a NED velocity and an earth-frame yaw rate only; roll and pitch follow
  the commanded horizontal acceleration a (from the response lag):
      thrust axis -z_body || (g e_3 - a_h)  =>  tilt = atan(|a_h| / g)
      pitch = atan2(-a_fwd, g), roll = atan2(a_right, sqrt(a_fwd^2 + g^2)) in the heading frame,
      R = Rz(yaw) Ry(pitch) Rx(roll);  yaw_{k+1} = yaw_k + psi_dot dt.
  The ground is z = 0: a multirotor never goes below it.

Limits and lag: |v| <= max_speed, |w| <= max_rate (norm-scaled, direction kept), then an
optional first-order response with time constant tau (exact discretization,
x_{k+1} = x_k + (1 - exp(-dt/tau)) (x_cmd - x_k); tau = 0 -> instantaneous).

Vehicles that are not `armed` are frozen (zero velocity, zero rates). Armed vehicles with
`follow` False get a zero command (hold) through the lag. `decay` rows (ArduPilot guided
timeout) have their velocity command shrunk at `decel` m/s^2 toward zero.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from controllers import so3

__all__ = ["World", "WorldConfig", "W_NONE", "W_BODY", "W_YAW_RATE", "AIRFRAMES"]

AIRFRAMES = ("rigid-body", "multirotor")
W_NONE, W_BODY, W_YAW_RATE = 0, 1, 2
GRAVITY = 9.80665  # m/s^2
_E3 = np.array([0.0, 0.0, 1.0])
_ORTHO_EVERY = 2000  # ticks between re-orthonormalizations (drift ~1e-16 per step)


@dataclass(frozen=True)
class WorldConfig:
    """Physics parameters. dt [s]; max_speed [m/s]; max_rate [rad/s]; response_time tau [s];
    decel [m/s^2] used by velocity decay."""

    airframe: str = "rigid-body"
    dt: float = 0.005
    max_speed: float = 10.0
    max_rate: float = 3.0
    response_time: float = 0.0
    decel: float = 2.5

    def __post_init__(self):
        if self.airframe not in AIRFRAMES:
            raise ValueError(f"airframe must be one of {AIRFRAMES}, got {self.airframe!r}")
        if not self.dt > 0:
            raise ValueError("dt must be > 0")


def _clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    """Scale rows of x (n, 3) so |x_i| <= limit, direction kept. limit may be inf."""
    if not np.isfinite(limit):
        return x
    # = np.linalg.norm(x, axis=-1, keepdims=True) bit for bit (what it computes for real input),
    # without its argument handling (a physics tick is a few dozen small numpy calls)
    nrm = np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=True))
    scale = np.minimum(1.0, limit / np.maximum(nrm, 1e-300))
    return x * scale


class World:
    """n vehicles, their state (true poses) and commands; `step()` advances one physics tick.

    State (all arrays shape (n, ...), float64):
      p_ned (n,3) [m; NED], R_ned_body (n,3,3) [body FRD -> NED], v_ned (n,3) [m/s; NED, actual],
      w_body (n,3) [rad/s; body FRD, actual], yaw (n,) [rad] (multirotor heading state).
    Commands (written by the autopilot):
      cmd_v (n,3) [m/s], cmd_v_body (n,) bool [True: cmd_v is body FRD, else NED],
      cmd_w (n,3) [rad/s; body], cmd_yaw_rate (n,) [rad/s; earth-frame psi_dot],
      cmd_w_mode (n,) int [W_NONE | W_BODY | W_YAW_RATE], armed (n,) bool, follow (n,) bool,
      decay (n,) bool.
    """

    def __init__(self, p0_ned: np.ndarray, R0_ned_body: np.ndarray, config: WorldConfig = WorldConfig()):
        p0 = np.array(p0_ned, dtype=float).reshape(-1, 3)
        R0 = np.array(R0_ned_body, dtype=float).reshape(-1, 3, 3)
        if p0.shape[0] != R0.shape[0]:
            raise ValueError("p0_ned and R0_ned_body must have the same number of vehicles")
        self.config = config
        self.n = n = p0.shape[0]
        self.dt = float(config.dt)
        self.tick = 0
        self.p_ned = p0
        self.v_ned = np.zeros((n, 3))
        self.w_body = np.zeros((n, 3))
        self.a_ned = np.zeros((n, 3))
        self.yaw_rate = np.zeros(n)
        self.multirotor = config.airframe == "multirotor"
        if self.multirotor:
            # a multirotor starts level at its initial heading
            _, _, self.yaw = so3.matrix_to_euler_zyx(R0)
            self.yaw = np.array(self.yaw, dtype=float)
            self.R_ned_body = so3.yaw_matrix(self.yaw)
        else:
            self.yaw = np.array(so3.matrix_to_euler_zyx(R0)[2], dtype=float)
            self.R_ned_body = so3.orthonormalize(R0)
        self.cmd_v = np.zeros((n, 3))
        self.cmd_v_body = np.zeros(n, dtype=bool)
        self.cmd_w = np.zeros((n, 3))
        self.cmd_yaw_rate = np.zeros(n)
        self.cmd_w_mode = np.zeros(n, dtype=np.int8)
        self.armed = np.zeros(n, dtype=bool)
        self.follow = np.zeros(n, dtype=bool)
        self.decay = np.zeros(n, dtype=bool)
        tau = float(config.response_time)
        self._alpha = 1.0 if tau <= 0 else 1.0 - np.exp(-self.dt / tau)
        self.tick_hooks: list[Callable[[float, np.ndarray, np.ndarray], None]] = []
        self.hooks_cpu_s = 0.0  # thread CPU spent in tick_hooks (the sensors), for --stats
        # exp(hat(w dt)) of the last step per vehicle: body rates change only when a setpoint
        # arrives (50 Hz vs 200 Hz physics), so most rows are reused (same input, same bits)
        self._wdt_last = np.full((n, 3), np.nan)
        self._exp_last = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()

    # -- time -------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Sim time [s] = tick * dt (exact multiple, no accumulated rounding)."""
        return self.tick * self.dt

    # -- queries ----------------------------------------------------------------------------
    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (p_ned (n,3), R_ned_body (n,3,3))."""
        return self.p_ned.copy(), self.R_ned_body.copy()

    def v_target_ned(self) -> np.ndarray:
        """The limited velocity command in NED that the vehicles are asked to follow now, (n,3)."""
        if self.cmd_v_body.any():
            v = np.where(self.cmd_v_body[:, None], np.einsum("nij,nj->ni", self.R_ned_body, self.cmd_v), self.cmd_v)
        else:  # no body-frame command (the usual frame 1 setpoints): the rotation is not needed
            v = self.cmd_v.copy()
        v = _clip_norm(v, self.config.max_speed)
        return np.where(self.follow[:, None], v, 0.0)

    # -- command helpers (single vehicle) ------------------------------------------------------
    def hold(self, i: int) -> None:
        """Zero command for vehicle i (position hold: stop where it is, through the lag)."""
        self.cmd_v[i] = 0.0
        self.cmd_v_body[i] = False
        self.cmd_w[i] = 0.0
        self.cmd_yaw_rate[i] = 0.0
        self.cmd_w_mode[i] = W_NONE
        self.decay[i] = False

    # -- physics ----------------------------------------------------------------------------
    def _exp_wdt(self, wdt: np.ndarray) -> np.ndarray:
        """so3.exp(wdt) (n, 3) -> (n, 3, 3), recomputed only for rows whose wdt changed since the
        last call (so3.exp is row-wise: a row's result does not depend on the other rows)."""
        changed = (wdt != self._wdt_last).any(axis=1)
        if changed.all():
            E = so3.exp(wdt)
        elif changed.any():
            E = self._exp_last.copy()
            E[changed] = so3.exp(wdt[changed])
        else:
            return self._exp_last
        self._wdt_last = wdt
        self._exp_last = E
        return E

    def step(self) -> None:
        """Advance every vehicle by one tick dt (vectorized)."""
        cfg = self.config
        dt = self.dt
        if self.decay.any():
            d = self.decay
            sp = np.linalg.norm(self.cmd_v[d], axis=1)
            # |v|_{k+1} = max(0, |v|_k - decel dt), direction kept
            k = np.maximum(0.0, sp - cfg.decel * dt) / np.maximum(sp, 1e-300)
            self.cmd_v[d] *= k[:, None]
            self.cmd_w[d] = 0.0
            self.cmd_yaw_rate[d] = 0.0
        v_tgt = self.v_target_ned()
        a = self._alpha
        if self.multirotor:
            yr_tgt = np.where(self.follow & (self.cmd_w_mode == W_YAW_RATE), self.cmd_yaw_rate, 0.0)
            yr_tgt = np.clip(yr_tgt, -cfg.max_rate, cfg.max_rate)
            v_new = self.v_ned + a * (v_tgt - self.v_ned)
            yr_new = self.yaw_rate + a * (yr_tgt - self.yaw_rate)
            frozen = ~self.armed
            v_new[frozen] = 0.0
            yr_new[frozen] = 0.0
            self.a_ned = (v_new - self.v_ned) / dt
            self.v_ned = v_new
            self.yaw_rate = yr_new
            p = self.p_ned + v_new * dt  # dp/dt = v_ned
            below = p[:, 2] > 0.0  # ground at z = 0 (NED down)
            if np.any(below):
                p[below, 2] = 0.0
                self.v_ned[below, 2] = np.minimum(self.v_ned[below, 2], 0.0)
            self.p_ned = p
            self.yaw = np.mod(self.yaw + yr_new * dt + np.pi, 2.0 * np.pi) - np.pi
            R_old = self.R_ned_body
            c, s = np.cos(self.yaw), np.sin(self.yaw)
            ax, ay = self.a_ned[:, 0], self.a_ned[:, 1]
            a_fwd = c * ax + s * ay  # horizontal acceleration in the heading frame
            a_right = -s * ax + c * ay
            pitch = np.arctan2(-a_fwd, GRAVITY)  # tilt = atan(|a_h| / g)
            roll = np.arctan2(a_right, np.hypot(a_fwd, GRAVITY))
            R_new = so3.euler_zyx_to_matrix(roll, pitch, self.yaw)
            # reported body rates: w = vee(log(R_k^T R_{k+1})) / dt
            self.w_body = so3.log(np.swapaxes(R_old, -1, -2) @ R_new) / dt
            self.R_ned_body = R_new
        else:
            R = self.R_ned_body
            w_tgt = np.where((self.cmd_w_mode == W_BODY)[:, None], self.cmd_w, 0.0)
            yaw_mode = self.cmd_w_mode == W_YAW_RATE
            if np.any(yaw_mode):
                # earth-frame psi_dot about NED down: w_body = R^T e3 psi_dot
                w_yaw = R[:, 2, :] * self.cmd_yaw_rate[:, None]
                w_tgt = np.where(yaw_mode[:, None], w_yaw, w_tgt)
            w_tgt = _clip_norm(w_tgt, cfg.max_rate)
            w_tgt = np.where(self.follow[:, None], w_tgt, 0.0)
            if a == 1.0:
                v_new, w_new = v_tgt, w_tgt
            else:
                v_new = self.v_ned + a * (v_tgt - self.v_ned)
                w_new = self.w_body + a * (w_tgt - self.w_body)
            frozen = ~self.armed
            if np.any(frozen):
                v_new = np.where(frozen[:, None], 0.0, v_new)
                w_new = np.where(frozen[:, None], 0.0, w_new)
            self.a_ned = (v_new - self.v_ned) / dt
            self.v_ned = v_new
            self.w_body = w_new
            self.p_ned = self.p_ned + v_new * dt  # p_{k+1} = p_k + R_k v_body dt (v_new = R_k v_body)
            R_new = R @ self._exp_wdt(w_new * dt)  # R_{k+1} = R_k exp(hat(w dt))
            if (self.tick + 1) % _ORTHO_EVERY == 0:
                R_new = so3.orthonormalize(R_new)
            self.R_ned_body = R_new
            self.yaw = so3.yaw_of(R_new)
        self.tick += 1
        if self.tick_hooks:
            t = self.t
            c0 = time.thread_time()
            for hook in self.tick_hooks:
                hook(t, self.p_ned.copy(), self.R_ned_body.copy())
            self.hooks_cpu_s += time.thread_time() - c0
