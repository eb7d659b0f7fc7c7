"""swarm-sitl: a multi-vehicle kinematic SITL that real MAVLink clients (MAVSDK, MAVProxy, pymavlink) accept.

Modules: `mav` (the only pymavlink import: MAVLink 2, common dialect, codec, signing, fast encoder),
`world` (vectorized physics), `autopilot` (one vehicle's PX4 / ArduCopter behaviour, composed of
`flight_modes`, `setpoint_intake`, `commands` and `params`), `fleet` (all vehicles, per-tick
checks), `telemetry` (the fleet's streams), `server` (sockets, paced sim clock), `cli`
(`swarm-sitl`), `testing` (free ports, process / thread harnesses), `sensors` (H4: the simulated
cameras and ranges on the bus).
"""
