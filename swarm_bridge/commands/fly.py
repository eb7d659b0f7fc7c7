"""`swarm-bridge fly SCENARIO --vehicle I=URL [...]`: the whole flight against vehicles already
running (hardware, or SITL someone else started), each at whatever home it has.

    swarm-bridge fly pyramid5 --vehicle 0=tcp:127.0.0.1:5760 --vehicle 1=tcp:127.0.0.1:5770 ...
        [--sensor-link I=URL ...] [--origin LAT,LON,ALT] [--duration S] [--json] [--rrd F | --no-record]

Vehicle I's agent talks to it over URL; the ground-station sensors need a link of their own to
every vehicle: `--sensor-link I=URL`, by default derived from URL for the SITL conventions
(ArduCopter `tcp:H:P` -> `tcp:H:P+2`, its SERIAL1; PX4 `udpin:H:14540+k` -> `udpout:127.0.0.1:18570+k`,
its GCS link). The shared NED origin is vehicle 0's home (HOME_POSITION, read over its sensor
link before the flight) unless `--origin` gives one. Then as `rehearse --sitl-binary`: preflight,
arm, takeoff, wait for the swarm, formation for `--duration` seconds (default the scenario's
[sim] duration), land; the live table, the summary, `--json` last line and the .rrd.

Exit codes: 0 converged, landed and disarmed, no failsafe, no vehicle failed; 1 otherwise; 2 bad
input; 130 interrupted before the formation.
"""

from __future__ import annotations

import argparse
import re
import sys
import threading
import time

from swarm_bridge.errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UserError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="swarm-bridge fly", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="built-in name or TOML path")
    ap.add_argument("--vehicle", action="append", default=[], metavar="I=URL", required=True,
                    help="agent I flies the vehicle at this pymavlink URL (repeat for every vehicle)")
    ap.add_argument("--sensor-link", action="append", default=[], metavar="I=URL",
                    help="the ground-station sensors' own link to vehicle I (default: derived from --vehicle)")
    ap.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                    help="shared NED origin (degrees, metres AMSL; default: vehicle 0's home)")
    ap.add_argument("--duration", type=float, default=None, help="seconds of formation control before landing")
    ap.add_argument("--airframe", default="multirotor", choices=("multirotor", "rigid-body"))
    ap.add_argument("--rrd", default=None)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--json", action="store_true", help="one JSON summary as the last line of stdout")
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--run-id", default=None)
    ap.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    ap.add_argument("--quiet", action="store_true", help="no live table")
    ap.add_argument("--origin-timeout", type=float, default=120.0, metavar="S",
                    help="how long to wait for vehicle 0's home (default 120)")
    return ap


def _pairs(items: list[str], flag: str) -> dict[int, str]:
    out: dict[int, str] = {}
    for it in items:
        i, sep, url = it.partition("=")
        if not sep or not i.strip().isdigit() or not url:
            raise UserError(f"{flag} {it!r}: expected I=URL (I the 0-based vehicle id)")
        if int(i) in out:
            raise UserError(f"{flag}: vehicle {int(i)} given twice")
        out[int(i)] = url
    return out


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


def find_origin(url: str, timeout_s: float, stop: threading.Event):
    """Vehicle's home (HOME_POSITION, requested at 1 Hz) as the shared origin. -> Geodetic."""
    from controllers.geodesy import Geodetic
    from swarm_bridge.mavlink_link import LinkError, VehicleLink, mavlink

    with VehicleLink(url, source_system=254, flight=True) as link:
        try:
            link.wait_heartbeat(min(timeout_s, 30.0), stop=stop.is_set)
        except LinkError as e:
            raise UserError(f"--vehicle 0: {e}") from None
        t0 = time.monotonic()
        t_req = -1e9
        while link.tel.home is None:
            if time.monotonic() - t0 > timeout_s:
                raise UserError(f"--vehicle 0 ({url}): no HOME_POSITION within {timeout_s:g} s (give --origin)")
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
        lat, lon, alt = link.tel.home[:3]
        return Geodetic(lat, lon, alt)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from swarm_bridge.cli_args import parse_origin
    from swarm_bridge.commands.rehearse import report, run_through, stop_on_signals
    from swarm_bridge.flight_rehearsal import FlightRehearsal
    from swarm_bridge.rehearsal import RehearsalConfig, RehearsalError

    urls = _pairs(args.vehicle, "--vehicle")
    sensor = _pairs(args.sensor_link, "--sensor-link")
    for i, url in urls.items():
        if i not in sensor:
            s = sensor_link_for(url)
            if s is None:
                raise UserError(f"--vehicle {i}={url}: give its --sensor-link {i}=URL (no SITL convention for it)")
            sensor[i] = s
    if args.no_record and args.rrd:
        raise UserError("--rrd needs the recorder: drop --no-record")
    table_stream = None if args.quiet else (sys.stderr if args.json else sys.stdout)
    cfg = RehearsalConfig(scenario=args.scenario, duration=args.duration, rrd=args.rrd, record=not args.no_record,
                          airframe=args.airframe, run_dir=args.run_dir, run_id=args.run_id, seed=args.seed,
                          table_stream=table_stream)
    origin = parse_origin(args.origin)
    with stop_on_signals() as stop:
        rh = FlightRehearsal(cfg, urls=urls, sensor_urls=sensor, origin=origin, stop_event=stop)
        if rh.origin is None:
            if 0 not in sensor:
                raise UserError("--vehicle 0 is needed to find the shared origin (or give --origin)")
            try:
                rh.origin = find_origin(sensor[0], args.origin_timeout, stop)
            except KeyboardInterrupt:  # stopped before the flight began
                return 130
        failure = run_through(rh, (RehearsalError,))
    return report(args, rh.summary(), failure or rh.error, rh.interrupted and not rh.core.rows,
                  prog="swarm-bridge fly")
