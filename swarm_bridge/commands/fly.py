"""`swarm-bridge fly SCENARIO --vehicle I=URL [...]`: the whole flight against vehicles already
running (hardware, or SITL someone else started), each at whatever home it has.

    swarm-bridge fly pyramid5 --vehicle 0=tcp:127.0.0.1:5760 --vehicle 1=tcp:127.0.0.1:5770 ...
        [--sensor-link I=URL ...] [--origin LAT,LON,ALT] [--duration S | --until-converged [HOLD_S]]
        [--connect-timeout S] [--rt-priority N] [--json] [--rrd F | --no-record]

Vehicle I's agent talks to it over URL; the ground-station sensors need a link of their own to
every vehicle (an ArduCopter serial port takes one client): `--sensor-link I=URL`, by default
derived from URL for the SITL conventions (ArduCopter `tcp:H:P` -> `tcp:H:P+2`, SERIAL0 -> its
SERIAL1; PX4 `udpin:H:14540+k` -> `udpout:127.0.0.1:18570+k`, its GCS link).

Before the flight every vehicle must answer on both links (a HEARTBEAT from the same system id;
refused TCP connections are retried: a SITL may still be booting) and report its home
(HOME_POSITION), within --connect-timeout. The shared NED origin is the point above the centroid
of the homes, at their mean altitude, unless --origin gives one; every home must lie inside the
scenario's [safety] geofence about it. Then as `rehearse --sitl-binary`: preflight, arm, takeoff,
wait for the swarm, formation for --duration seconds (default the scenario's [sim] duration),
land; the live table, the summary, `--json` last line and the .rrd.

Exit codes: 0 converged, landed and disarmed, no failsafe, no vehicle failed; 3 completed with
faults (the vehicles that flew converged and every vehicle not lost is down and disarmed, but a
vehicle failed or was lost, or a failsafe fired); 1 otherwise, or a vehicle unreachable; 2 bad
input; 130 interrupted before the formation.
"""

from __future__ import annotations

import argparse
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from controllers.geodesy import Geodetic
from swarm_bridge.cli_args import Parser, integer, positive
from swarm_bridge.errors import UserError
from swarm_bridge.realtime import BASE_RANGE


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="swarm-bridge fly", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="built-in name or TOML path")
    ap.add_argument("--vehicle", action="append", default=[], metavar="I=URL", required=True,
                    help="agent I flies the vehicle at this pymavlink URL (repeat for every vehicle)")
    ap.add_argument("--sensor-link", action="append", default=[], metavar="I=URL",
                    help="the ground-station sensors' own link to vehicle I (default: derived from --vehicle)")
    ap.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                    help="shared NED origin (degrees, metres AMSL; default: vehicle 0's home)")
    ap.add_argument("--duration", type=positive(3600.0), default=None,
                    help="seconds of formation control before landing (default: the scenario's [sim] duration)")
    ap.add_argument("--airframe", default="multirotor", choices=("multirotor", "rigid-body"))
    ap.add_argument("--rrd", default=None)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--json", action="store_true", help="one JSON summary as the last line of stdout")
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--run-id", default=None)
    ap.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    ap.add_argument("--quiet", action="store_true", help="no live table")
    ap.add_argument("--connect-timeout", type=positive(3600.0), default=120.0, metavar="S",
                    help="how long to wait for every vehicle's HEARTBEAT on both links and its home (default 120: "
                         "ArduCopter SITL sets its home 20-40 s after boot)")
    ap.add_argument("--until-converged", dest="until_converged", type=positive(3600.0), nargs="?", const=3.0,
                    default=None, metavar="HOLD_S",
                    help="land once the formation has stayed converged for HOLD_S seconds (default 3); "
                         "--duration stays the cap")
    ap.add_argument("--rt-priority", type=integer(*BASE_RANGE), default=None, metavar="N",
                    help="run the camera -> setpoint path SCHED_FIFO: the ground sensors at priority N (1..97), the "
                         "hub's router threads at N + 1, the agents at N + 2; needs root or ulimit -r >= N + 2 "
                         "(docs/performance.md)")
    return ap


def sensor_link_for(url: str) -> str | None:
    """The second link of a SITL vehicle from its agent link (ArduCopter SERIAL0 -> SERIAL1, PX4
    offboard -> GCS); None when there is no such convention (give --sensor-link)."""
    m = re.fullmatch(r"tcp:([^:]+):(\d+)", url)
    if m:
        return f"tcp:{m.group(1)}:{int(m.group(2)) + 2}"
    m = re.fullmatch(r"udpin:([^:]+):(\d+)", url)
    if m and 14540 <= int(m.group(2)) <= 14549:
        return f"udpout:127.0.0.1:{18570 + int(m.group(2)) - 14540}"
    return None


class Unreachable(Exception):
    """A vehicle did not answer in time (one line: which link and what was missing)."""


@dataclass
class Surveyed:
    """What one link of a vehicle said before the flight."""

    sysid: int
    autopilot: str
    home: Geodetic | None


def _tcp_accepts(url: str) -> None:
    """OSError unless a tcp:H:P URL accepts a connection (probed with a bare socket: pymavlink's
    own TCP open prints and sleeps on every refusal)."""
    m = re.fullmatch(r"tcp:([^:]+):(\d+)", url)
    if m:
        socket.create_connection((m.group(1), int(m.group(2))), timeout=1.0).close()


def survey_link(url: str, what: str, need_home: bool, timeout_s: float, stop: threading.Event) -> Surveyed:
    """Connect to `url` (retrying a refused TCP connection: the vehicle may still be booting),
    wait for its HEARTBEAT and, if `need_home`, its HOME_POSITION (asked for at 0.2 Hz), then
    close the link (an ArduCopter serial takes one client: the agent or the sensors get it next).
    Unreachable after timeout_s."""
    from swarm_bridge.mavlink_link import LinkError, VehicleLink, mavlink

    deadline = time.monotonic() + timeout_s
    link = None
    try:
        while link is None:
            try:
                _tcp_accepts(url)
                link = VehicleLink(url, source_system=254, flight=True)
            except (UserError, OSError) as e:
                if time.monotonic() > deadline:
                    raise Unreachable(f"{what} ({url}): cannot connect within {timeout_s:g} s "
                                      f"({str(e).rsplit(': ', 1)[-1]})") from None
                if stop.wait(0.5):
                    raise KeyboardInterrupt from None
        try:
            link.wait_heartbeat(max(0.1, deadline - time.monotonic()), stop=stop.is_set)
        except LinkError:
            if stop.is_set():
                raise KeyboardInterrupt from None
            raise Unreachable(f"{what} ({url}): no vehicle HEARTBEAT within {timeout_s:g} s") from None
        t_req = -1e9
        while need_home and link.tel.home is None:
            if time.monotonic() > deadline:
                raise Unreachable(f"{what} ({url}): no HOME_POSITION within {timeout_s:g} s (no position fix yet? "
                                  f"give --origin, or a longer --connect-timeout)")
            if stop.is_set():
                raise KeyboardInterrupt
            if time.monotonic() - t_req > 5.0:
                t_req = time.monotonic()
                try:
                    link.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (242.0, 1e6), retries=1)
                except LinkError:
                    pass
            link.poll(wait_s=0.1)
            link.heartbeat_due()
        home = Geodetic(*link.tel.home[:3]) if link.tel.home is not None else None
        return Surveyed(int(link.target_system), link.autopilot or "generic", home)
    finally:
        if link is not None:
            link.close()


def survey(urls: dict[int, str], sensor_urls: dict[int, str], need_homes: bool, timeout_s: float,
           stop: threading.Event) -> dict[int, Geodetic | None]:
    """Every vehicle over both its links at once (threads: ArduCopter takes 20-40 s to its first
    home): both answer, they are the same vehicle (one system id per vehicle), and no two vehicles
    are the same. -> vehicle -> home (None unless need_homes). Unreachable / UserError."""
    jobs = [(i, "agent", url, f"--vehicle {i}", False) for i, url in urls.items()]
    jobs += [(i, "sensors", sensor_urls[i], f"--sensor-link {i}", need_homes) for i in urls]
    out: dict[tuple[int, str], Surveyed | BaseException] = {}

    def work(i, role, url, what, home):
        try:
            out[(i, role)] = survey_link(url, what, home, timeout_s, stop)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            out[(i, role)] = e

    threads = [threading.Thread(target=work, args=j, daemon=True) for j in jobs]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():
            t.join(0.2)
    errors = [out[(i, r)] for i, r, *_ in jobs if isinstance(out[(i, r)], BaseException)]
    if any(isinstance(e, KeyboardInterrupt) for e in errors):
        raise KeyboardInterrupt
    if errors:
        raise errors[0]
    by_sysid: dict[int, int] = {}
    for i in sorted(urls):
        a, s = out[(i, "agent")], out[(i, "sensors")]
        if a.sysid != s.sysid:
            raise UserError(f"--vehicle {i} reaches system {a.sysid} but its sensor link {sensor_urls[i]} reaches "
                            f"system {s.sysid}: both links must reach the same vehicle")
        if a.sysid in by_sysid:
            raise UserError(f"--vehicle {by_sysid[a.sysid]} and --vehicle {i} are the same vehicle (system id "
                            f"{a.sysid}): every vehicle needs its own system id")
        by_sysid[a.sysid] = i
    return {i: out[(i, "sensors")].home for i in sorted(urls)}


def centroid_origin(homes: list[Geodetic]) -> Geodetic:
    """The shared origin of a fleet: the point above the centroid of its homes (the mean of their
    NED positions about the first one), at their mean altitude, so the scenario's frame (its
    formation and geofence, centred on the origin) sits over the fleet."""
    from controllers.geodesy import geodetic_to_ned, ned_to_geodetic

    h0 = homes[0]
    p = geodetic_to_ned(np.array([h.lat_deg for h in homes]), np.array([h.lon_deg for h in homes]),
                        np.array([h.alt_m for h in homes]), h0)
    lat, lon, _ = ned_to_geodetic(p.mean(axis=0), h0)
    return Geodetic(float(lat), float(lon), float(np.mean([h.alt_m for h in homes])))


def check_geofence(sc, homes: dict[int, Geodetic], origin: Geodetic) -> None:
    """Every home inside the scenario's [safety] geofence (horizontally) in the shared frame,
    else UserError: the vehicle would take off into a geofence failsafe."""
    from controllers.geodesy import geodetic_to_ned

    lo, hi = sc.safety.geofence_min, sc.safety.geofence_max
    if lo is None or hi is None:
        return
    for i, h in sorted(homes.items()):
        p = geodetic_to_ned(h.lat_deg, h.lon_deg, h.alt_m, origin)
        if not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1]):
            raise UserError(f"--vehicle {i}: its home is at N {p[0]:.1f} m, E {p[1]:.1f} m of the shared origin "
                            f"{origin.lat_deg:.7f},{origin.lon_deg:.7f}, outside the scenario's [safety] geofence "
                            f"(N {lo[0]:g}..{hi[0]:g}, E {lo[1]:g}..{hi[1]:g} m): move it, or widen the geofence")


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from swarm_bridge.cli_args import parse_origin, parse_vehicle_urls
    from swarm_bridge.commands.rehearse import report, run_through
    from swarm_bridge.procs import stop_on_signals
    from swarm_bridge.flight_rehearsal import FlightRehearsal
    from swarm_bridge.rehearsal import RehearsalConfig, RehearsalError

    urls = parse_vehicle_urls(args.vehicle, "--vehicle")
    sensor = parse_vehicle_urls(args.sensor_link, "--sensor-link")
    extra = sorted(set(sensor) - set(urls))
    if extra:
        raise UserError(f"--sensor-link {extra[0]}: no --vehicle {extra[0]}=URL")
    for i, url in urls.items():
        if i not in sensor:
            s = sensor_link_for(url)
            if s is None:
                raise UserError(f"--vehicle {i}={url}: give its --sensor-link {i}=URL (no SITL convention for it)")
            sensor[i] = s
    for i in urls:
        if sensor[i] == urls[i]:
            raise UserError(f"--sensor-link {i}: {sensor[i]} is the agent's link too; the sensors need a link of their own")
    if args.no_record and args.rrd:
        raise UserError("--rrd needs the recorder: drop --no-record")
    table_stream = None if args.quiet else (sys.stderr if args.json else sys.stdout)
    cfg = RehearsalConfig(scenario=args.scenario, duration=args.duration, until_converged_s=args.until_converged,
                          rrd=args.rrd, record=not args.no_record, airframe=args.airframe, run_dir=args.run_dir,
                          run_id=args.run_id, seed=args.seed, table_stream=table_stream, rt_priority=args.rt_priority)
    origin = parse_origin(args.origin)
    with stop_on_signals() as stop:
        rh = FlightRehearsal(cfg, urls=urls, sensor_urls=sensor, origin=origin, stop_event=stop)
        print(f"swarm-bridge fly: waiting for {len(urls)} vehicles (HEARTBEAT on both links"
              f"{'' if origin else ', home'}; up to {args.connect_timeout:g} s)", file=sys.stderr, flush=True)
        try:
            homes = survey(urls, sensor, need_homes=True, timeout_s=args.connect_timeout, stop=stop)
        except KeyboardInterrupt:  # stopped before the flight began
            return 130
        except Unreachable as e:
            print(f"swarm-bridge fly: {e}", file=sys.stderr)
            return 1
        if rh.origin is None:
            rh.origin = centroid_origin([homes[i] for i in sorted(homes)])
        check_geofence(rh.scenario, homes, rh.origin)
        failure = run_through(rh, (RehearsalError,))
    return report(args, rh.summary(), failure or rh.error, rh.interrupted and not rh.core.rows,
                  prog="swarm-bridge fly", title="flight")
