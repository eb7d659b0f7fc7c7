"""One profile per autopilot flavour: what the bridge's link and the SITL stub both need to know.

A profile is data only (no pymavlink, no I/O): the HEARTBEAT identity, the modes and their
numbers (DO_SET_MODE parameters and the HEARTBEAT.custom_mode encoding), the offboard / guided
mode, the frames and SET_POSITION_TARGET_LOCAL_NED masks accepted, the setpoint timeout and what
happens after it, takeoff and landing, and the parameters the vehicle exposes. The link
(`swarm_bridge.mavlink_link`, `swarm_bridge.flight`) reads it to command a vehicle; the stub
(`sitl.autopilot`, `sitl.fleet`) reads it to behave as that autopilot does. Sources:
/work/shared/reference/mavlink.md (PX4 `mavlink_receiver.cpp` and parameters, ArduCopter
`GCS_Mavlink.cpp` and parameters).

A new flavour is one more `AutopilotProfile` in `PROFILES` (tests/test_autopilot_profiles.py flies
one defined only in the test through the stub and the link).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Mode", "ParamSpec", "AutopilotProfile", "PX4", "ARDUPILOT", "PROFILES", "NAMES", "profile",
           "profile_for_heartbeat", "px4_custom_mode"]

# MAV_AUTOPILOT (HEARTBEAT.autopilot) and MAV_TYPE values (MAVLink common)
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4 = 3, 12
MAV_TYPE_QUADROTOR = 2
MAV_RESULT_DENIED, MAV_RESULT_FAILED = 2, 4
MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32 = 2, 6, 9


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 HEARTBEAT.custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return (int(main) << 16) | (int(sub) << 24)


@dataclass(frozen=True)
class Mode:
    """One flight mode. `number`: DO_SET_MODE (176) param2, param3 (PX4: main, sub mode;
    ArduPilot: mode number, 0). `custom_mode`: its HEARTBEAT.custom_mode."""

    name: str
    number: tuple[int, int]
    custom_mode: int


@dataclass(frozen=True)
class ParamSpec:
    """One vehicle parameter: default, MAV_PARAM_TYPE, range. `bound`: "max_speed" or "sysid"
    for a read-only parameter whose value is the vehicle's (times `scale`), else None."""

    name: str
    default: float
    ptype: int
    lo: float
    hi: float
    bound: str | None = None
    scale: float = 1.0

    def value_range(self, sysid: int, max_speed: float) -> tuple[float, float, float]:
        """(value, lo, hi) of this parameter on a vehicle."""
        if self.bound is None:
            return self.default, self.lo, self.hi
        v = (max_speed if self.bound == "max_speed" else sysid) * self.scale
        return v, v, v


@dataclass(frozen=True)
class AutopilotProfile:
    """What one autopilot flavour does on MAVLink (see the module docstring)."""

    name: str  # the CLI's --autopilot value
    mav_autopilot: int  # HEARTBEAT.autopilot
    mav_type: int  # HEARTBEAT.type of the vehicle
    modes: tuple[Mode, ...]
    offboard_mode: str  # the mode that follows external setpoints (PX4 OFFBOARD, ArduPilot GUIDED)
    initial_mode: str  # at boot
    hold_modes: frozenset  # modes that hold position (no RC, no mission here)
    land_mode: str
    takeoff_mode: str | None  # a mode that takes off (PX4 AUTO.TAKEOFF); None: NAV_TAKEOFF only
    after_takeoff_mode: str | None  # the mode a finished takeoff switches to; None: stays
    takeoff_in_offboard_only: bool  # NAV_TAKEOFF accepted only in the offboard mode (ArduPilot)
    takeoff_alt_amsl: bool  # NAV_TAKEOFF param7 AMSL (PX4) or above home (ArduPilot)
    takeoff_alt_param: str | None  # param7 NaN -> this parameter above home; None -> refused
    frames: frozenset  # SET_POSITION_TARGET_LOCAL_NED coordinate_frame accepted
    frames_rigid_body: frozenset  # more frames accepted by a non-multirotor airframe
    position_feedforward: bool  # #84 position + velocity feed-forward (type_mask 1472) accepted
    setpoints_outside_offboard: bool  # setpoints stored in any mode (PX4), else dropped outside it
    offboard_needs_setpoints: bool  # entering / arming in the offboard mode needs a fresh setpoint
    setpoint_timeout_param: str  # seconds without setpoints after which the vehicle stops following
    setpoint_loss_failsafe: bool  # True: leave the offboard mode (failsafe action); False: slow to a stop
    failsafe_action_param: str | None  # PX4 COM_OBL_RC_ACT: its value selects the failsafe mode
    failsafe_modes: tuple  # ((action value, mode), ...) after setpoint loss
    failsafe_default_mode: str | None  # the failsafe mode of every other action value
    yaw_behavior_param: str | None  # ArduPilot WP_YAW_BEHAVIOR: != 0 faces travel when yaw is ignored
    attitude_strict: bool  # SET_ATTITUDE_TARGET needs thrust and a unit quaternion (ArduPilot)
    ground_ignores_setpoints: bool  # landed in the offboard mode: velocity ignored until takeoff
    refusal: int  # MAV_RESULT for a refused command (PX4 DENIED, ArduPilot FAILED)
    param_bytewise: bool  # INT32 parameters travel bytewise in the float (PX4), else C cast
    sw_version: int  # AUTOPILOT_VERSION.flight_sw_version
    params: tuple[ParamSpec, ...]
    estimator_bad_flags: int  # estimator status bits that mean "estimate not valid"
    estimator_from_ekf_report: bool  # estimator flags from EKF_STATUS_REPORT (ArduPilot), else ESTIMATOR_STATUS
    hold_thrust: float = 0.5  # SET_ATTITUDE_TARGET thrust that holds altitude

    def __post_init__(self):
        names = {m.name for m in self.modes}
        need = {self.offboard_mode, self.initial_mode, self.land_mode, *self.hold_modes}
        need |= {m for m in (self.takeoff_mode, self.after_takeoff_mode, self.failsafe_default_mode) if m is not None}
        need |= {m for _, m in self.failsafe_modes}
        if not need <= names:
            raise ValueError(f"autopilot profile {self.name}: modes {sorted(need - names)} not defined")

    # -- modes ---------------------------------------------------------------------------------
    def mode(self, name: str) -> Mode:
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(f"{self.name}: no mode {name!r}")

    def custom_mode(self, name: str) -> int:
        return self.mode(name).custom_mode

    def mode_by_number(self, main: int, sub: int) -> str | None:
        """The mode DO_SET_MODE (param2 main, param3 sub) selects, or None. A sub mode that does
        not exist falls back to the main mode alone, except for main modes that are only their
        sub modes (PX4 AUTO)."""
        exact = [m for m in self.modes if m.number == (main, sub)]
        if exact:
            return exact[0].name
        subs = [m for m in self.modes if m.number[0] == main]
        if any(m.number[1] != 0 for m in subs):
            return None
        return subs[0].name if subs else None

    def mode_name(self, custom_mode: int) -> str:
        """The name of the main mode a HEARTBEAT.custom_mode reports (PX4 AUTO.* -> "AUTO"), else MODE<n>."""
        main = self.main_mode(custom_mode)
        subs = [m for m in self.modes if m.number[0] == main]
        if not subs:
            return f"MODE{main}"
        plain = [m for m in subs if m.number[1] == 0]
        return plain[0].name if plain else subs[0].name.split(".")[0]

    def main_mode(self, custom_mode: int) -> int:
        """The main mode number inside a HEARTBEAT.custom_mode."""
        main = self.mode(self.offboard_mode)
        if main.custom_mode != main.number[0]:  # packed (PX4: bits 16-23)
            return (int(custom_mode) >> 16) & 0xFF
        return int(custom_mode)

    def is_offboard(self, custom_mode: int) -> bool:
        """HEARTBEAT.custom_mode says the offboard mode (main mode compared, as PX4 reports it)."""
        return self.main_mode(custom_mode) == self.mode(self.offboard_mode).number[0]

    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        """DO_SET_MODE (176) params 1-3 for mode `name` (param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)."""
        main, sub = self.mode(name).number
        return 1.0, float(main), float(sub)

    def param(self, name: str) -> ParamSpec:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(f"{self.name}: no parameter {name!r}")


def _px4_mode(name: str, main: int, sub: int = 0) -> Mode:
    return Mode(name, (main, sub), px4_custom_mode(main, sub))


PX4 = AutopilotProfile(
    name="px4", mav_autopilot=MAV_AUTOPILOT_PX4, mav_type=MAV_TYPE_QUADROTOR,
    modes=(_px4_mode("MANUAL", 1), _px4_mode("ALTCTL", 2), _px4_mode("POSCTL", 3), _px4_mode("AUTO.READY", 4, 1),
           _px4_mode("AUTO.TAKEOFF", 4, 2), _px4_mode("AUTO.LOITER", 4, 3), _px4_mode("AUTO.MISSION", 4, 4),
           _px4_mode("AUTO.RTL", 4, 5), _px4_mode("AUTO.LAND", 4, 6), _px4_mode("ACRO", 5),
           _px4_mode("OFFBOARD", 6), _px4_mode("STABILIZED", 7)),
    offboard_mode="OFFBOARD", initial_mode="AUTO.LOITER", hold_modes=frozenset({"POSCTL", "ALTCTL", "AUTO.LOITER"}),
    land_mode="AUTO.LAND", takeoff_mode="AUTO.TAKEOFF", after_takeoff_mode="AUTO.LOITER",
    takeoff_in_offboard_only=False, takeoff_alt_amsl=True, takeoff_alt_param="MIS_TAKEOFF_ALT",
    frames=frozenset({1, 8}), frames_rigid_body=frozenset({12}), position_feedforward=True,
    setpoints_outside_offboard=True, offboard_needs_setpoints=True,
    setpoint_timeout_param="COM_OF_LOSS_T", setpoint_loss_failsafe=True, failsafe_action_param="COM_OBL_RC_ACT",
    failsafe_modes=((0, "POSCTL"), (4, "AUTO.LAND")), failsafe_default_mode="AUTO.LOITER",
    yaw_behavior_param=None, attitude_strict=False, ground_ignores_setpoints=False, refusal=MAV_RESULT_DENIED,
    param_bytewise=True, sw_version=(1 << 24) | (15 << 16) | (0 << 8) | 255,  # 1.15.0 release
    params=(
        ParamSpec("COM_OF_LOSS_T", 1.0, MAV_PARAM_TYPE_REAL32, 0.0, 60.0),
        ParamSpec("COM_OBL_RC_ACT", 0, MAV_PARAM_TYPE_INT32, 0, 7),  # 0 position hold, 4 land, ...
        ParamSpec("MIS_TAKEOFF_ALT", 2.5, MAV_PARAM_TYPE_REAL32, 0.0, 1000.0),
        ParamSpec("MPC_XY_VEL_MAX", 0.0, MAV_PARAM_TYPE_REAL32, 0.0, 0.0, bound="max_speed"),
        ParamSpec("MAV_SYS_ID", 0, MAV_PARAM_TYPE_INT32, 0, 0, bound="sysid"),
    ),
    # PX4 v1.16 raises bits 0-9 together once its EKF is aligned (0x3ff, CONST_POS_MODE included, in
    # SIH with GPS): only its glitch and accelerometer bits say the estimate is bad
    estimator_bad_flags=1024 | 2048, estimator_from_ekf_report=False,
)

ARDUPILOT = AutopilotProfile(
    name="ardupilot", mav_autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=MAV_TYPE_QUADROTOR,
    modes=tuple(Mode(n, (k, 0), k) for n, k in (
        ("STABILIZE", 0), ("ACRO", 1), ("ALT_HOLD", 2), ("AUTO", 3), ("GUIDED", 4), ("LOITER", 5), ("RTL", 6),
        ("CIRCLE", 7), ("LAND", 9), ("POSHOLD", 16), ("BRAKE", 17), ("GUIDED_NOGPS", 20))),
    offboard_mode="GUIDED", initial_mode="STABILIZE",
    hold_modes=frozenset({"STABILIZE", "ALT_HOLD", "LOITER", "POSHOLD", "BRAKE"}),
    land_mode="LAND", takeoff_mode=None, after_takeoff_mode=None,
    takeoff_in_offboard_only=True, takeoff_alt_amsl=False, takeoff_alt_param=None,
    frames=frozenset({1, 7, 8, 9}), frames_rigid_body=frozenset(), position_feedforward=False,
    setpoints_outside_offboard=False, offboard_needs_setpoints=False,
    setpoint_timeout_param="GUID_TIMEOUT", setpoint_loss_failsafe=False, failsafe_action_param=None,
    failsafe_modes=(), failsafe_default_mode=None,
    yaw_behavior_param="WP_YAW_BEHAVIOR", attitude_strict=True, ground_ignores_setpoints=True,
    refusal=MAV_RESULT_FAILED, param_bytewise=False, sw_version=(4 << 24) | (5 << 16) | (0 << 8) | 255,
    params=(
        ParamSpec("GUID_TIMEOUT", 3.0, MAV_PARAM_TYPE_REAL32, 0.1, 5.0),
        ParamSpec("WP_YAW_BEHAVIOR", 2, MAV_PARAM_TYPE_INT8, 0, 3),  # != 0: face the direction of travel
        ParamSpec("WPNAV_SPEED", 0.0, MAV_PARAM_TYPE_REAL32, 0.0, 0.0, bound="max_speed", scale=100.0),  # cm/s
        ParamSpec("SYSID_THISMAV", 0, MAV_PARAM_TYPE_REAL32, 0, 0, bound="sysid"),
    ),
    estimator_bad_flags=128 | 1024 | 32768,  # const pos mode, uninitialized, GPS glitching
    estimator_from_ekf_report=True,
)

PROFILES = (PX4, ARDUPILOT)
NAMES = tuple(p.name for p in PROFILES)


def profile(name_or_profile, profiles: tuple = PROFILES) -> AutopilotProfile:
    """The profile named `name` (an AutopilotProfile passes through). ValueError names the choices."""
    if isinstance(name_or_profile, AutopilotProfile):
        return name_or_profile
    for p in profiles:
        if p.name == name_or_profile:
            return p
    raise ValueError(f"autopilot must be one of {tuple(p.name for p in profiles)}, got {name_or_profile!r}")


def profile_for_heartbeat(mav_autopilot: int, profiles: tuple = PROFILES) -> AutopilotProfile | None:
    """The profile of a vehicle whose HEARTBEAT.autopilot is `mav_autopilot`, or None."""
    for p in profiles:
        if p.mav_autopilot == mav_autopilot:
            return p
    return None
