"""The parameters a rehearsal sets on its simulated vehicles before flight, as an operator would
with a ground station: which (`vehicle_params`, pure) and the PARAM_SET exchange that sets them
(`set_vehicle_params`).
"""

from __future__ import annotations

import time

from swarm_bridge import autopilot_profiles, procs

from .rehearsal_config import RehearsalConfig


def vehicle_params(cfg: RehearsalConfig) -> dict[str, float]:
    """ArduCopter with the rigid-body airframe gets WP_YAW_BEHAVIOR = 0, so its heading follows
    the agent's body rates instead of turning to face the direction of travel (velocity setpoints
    with yaw ignored, type_mask 3527). PX4 at --speedup X > 2 gets COM_OF_LOSS_T = X / 2 s (0.5 s
    of wall time at the nominal speedup) unless cfg.scale_offboard_timeout is False."""
    params: dict[str, float] = {}
    prof = autopilot_profiles.profile(cfg.autopilot)
    if prof.yaw_behavior_param is not None and cfg.airframe == "rigid-body":
        params[prof.yaw_behavior_param] = 0.0
    if prof.setpoint_loss_failsafe and cfg.scale_offboard_timeout and cfg.speedup > 2.0:
        # PX4's offboard-loss timeout (1 s sim) shrinks to 0.2 s of wall time at speedup 5, less
        # than a loaded host stalls a process: keep the wall-clock tolerance of speedup 2
        params[prof.setpoint_timeout_param] = cfg.speedup / 2.0
    return params


def set_vehicle_params(urls: list[str], params: dict[str, float], timeout: float = 5.0) -> None:
    """PARAM_SET `params` on vehicle i at urls[i] (system id i + 1) and wait for each PARAM_VALUE
    echo, re-sending what is unconfirmed every 0.5 s; ChildError("sitl", ...) after `timeout` s."""
    if not params:
        return
    from swarm_bridge.mavlink_link import VehicleLink, mavlink

    links = [VehicleLink(url, source_system=250) for url in urls]
    try:
        pending = {(i, name) for i in range(len(urls)) for name in params}
        deadline = time.monotonic() + timeout
        next_send = 0.0
        while pending:
            now = time.monotonic()
            if now > deadline:
                i, name = sorted(pending)[0]
                raise procs.ChildError("sitl", f"vehicle {i}: no PARAM_VALUE for {name} within {timeout:g} s")
            if now >= next_send:
                for i, name in pending:
                    links[i].conn.mav.param_set_send(i + 1, 1, name.encode(), float(params[name]),
                                                     mavlink.MAV_PARAM_TYPE_REAL32)
                next_send = now + 0.5
            for i, link in enumerate(links):
                while True:
                    m = link.conn.recv_match(type="PARAM_VALUE", blocking=False)
                    if m is None:
                        break
                    name = m.param_id.split("\x00", 1)[0] if isinstance(m.param_id, str) else m.param_id
                    if (i, name) in pending and abs(m.param_value - params[name]) < 1e-6:
                        pending.discard((i, name))
            time.sleep(0.01)
    finally:
        for link in links:
            link.close()
