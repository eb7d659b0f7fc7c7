"""A user-space TCP relay that adds latency to a link (the kernel here has no `tc netem`).

    python -m swarm_bridge.relay --listen 10.77.1.1:7448 --to 127.0.0.1:7447 --delay-ms 10

Every connection accepted on --listen is forwarded to --to; each chunk read in either direction
is written out `delay_ms` after it was read (one-way delay, order kept, no rate limit). Prints
`swarm-bridge relay: ready` once listening; SIGINT / SIGTERM close every connection and exit 0.
Used between an agent host's router and the ground station's (swarm_bridge.multihost,
`HostsConfig.link_delay_ms`) to rehearse a slow radio link.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
import time

from swarm_bridge.cli_args import non_negative

READY = "swarm-bridge relay: ready"


def _hostport(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"{s!r}: expected HOST:PORT")
    return host, int(port)


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float) -> None:
    """Copy reader -> writer, each chunk `delay_s` after it was read."""
    q: asyncio.Queue = asyncio.Queue()

    async def pump_out() -> None:
        while True:
            due, data = await q.get()
            if data is None:
                break
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()

    out = asyncio.ensure_future(pump_out())
    try:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            await q.put((time.monotonic() + delay_s, data))
    except (ConnectionError, OSError):
        pass
    finally:
        await q.put((0.0, None))
        try:
            await out
        except (ConnectionError, OSError):
            pass
        try:
            writer.close()
        except Exception:
            pass


async def serve(listen: tuple[str, int], to: tuple[str, int], delay_s: float, stop: asyncio.Event) -> None:
    async def on_client(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            r2, w2 = await asyncio.open_connection(*to)
        except OSError:
            w.close()
            return
        await asyncio.gather(_pipe(r, w2, delay_s), _pipe(r2, w, delay_s))

    server = await asyncio.start_server(on_client, *listen)
    print(READY, flush=True)
    async with server:
        await stop.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-bridge relay", description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", type=_hostport, required=True, metavar="HOST:PORT")
    ap.add_argument("--to", type=_hostport, required=True, metavar="HOST:PORT")
    ap.add_argument("--delay-ms", type=non_negative(60000.0), default=0.0, help="one-way delay added to every chunk (ms)")
    a = ap.parse_args(argv)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(s, stop.set)
    try:
        loop.run_until_complete(serve(a.listen, a.to, a.delay_ms / 1e3, stop))
    except OSError as e:
        print(f"swarm-bridge relay: error: {e}", file=sys.stderr)
        return 2
    finally:
        loop.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
