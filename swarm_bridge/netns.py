"""Hosts as Linux network namespaces: a ground station and k agent hosts on veth links.

    with NetnsLab(k=2) as lab:                      # ip netns add ..., veth pairs, addresses
        argv = lab.wrap("h1", ["swarm-bridge", ...]) # ip netns exec <ns of h1> ...
        lab.set_link("h1", up=False)                 # partition h1's network link
    # every namespace deleted (its veths with it); processes left inside are SIGKILLed

Topology (point to point, addresses inside the namespaces only, so nothing is visible outside):

    gs --- net  10.<a>.<k>.1/30 <-> 10.<a>.<k>.2/30 --- h<k>   the network between the machines (zenoh)
    gs --- vehicle  10.<b>.<k>.1/30 <-> 10.<b>.<k>.2/30 --- h<k>   only when `vehicle_links`

The second pair stands for the link between a companion computer and its autopilot (a serial
line or the vehicle's own Ethernet): in a rehearsal the simulated vehicles live in the ground
station's SITL process, but in the field a companion computer's MAVLink never crosses the
network that carries the bus, so a partition of the network (`set_link`) leaves it up.

Names are unique per lab (`sbh<pid><rand>-<host>`), so concurrent test runs cannot collide.
Needs CAP_NET_ADMIN (root); `netns_available()` says why not when it is refused.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import time
from dataclasses import dataclass

__all__ = ["NetnsLab", "NetnsError", "netns_available", "Host"]


class NetnsError(RuntimeError):
    pass


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip() or r.returncode}")
    return r


def netns_available() -> str | None:
    """None if this process can create network namespaces, else the reason it cannot."""
    name = f"sbhprobe{os.getpid()}{secrets.token_hex(2)}"
    try:
        r = _ip("netns", "add", name, check=False)
    except (OSError, subprocess.SubprocessError) as e:
        return f"ip netns not usable: {e}"
    if r.returncode != 0:
        return f"ip netns add refused: {r.stderr.strip()}"
    _ip("netns", "del", name, check=False)
    return None


@dataclass
class Host:
    """One namespace: `name` (gs, h1 ... hk), `ns` (its netns name), its address on the network
    link (`addr`: the ground station has one per agent host, see `NetnsLab.gs_addr`) and on
    the vehicle link (`vehicle_addr`)."""

    name: str
    ns: str
    addr: str | None = None
    vehicle_addr: str | None = None


class NetnsLab:
    """The ground station `gs` and agent hosts `h1..hk` (see the module docstring)."""

    def __init__(self, k: int = 2, vehicle_links: bool = True, net_octet: int = 77, vehicle_octet: int = 78):
        if k < 1:
            raise ValueError("k >= 1 agent hosts")
        self.k = k
        self.vehicle_links = vehicle_links
        self.tag = f"sbh{os.getpid()}{secrets.token_hex(2)}"
        self.hosts: dict[str, Host] = {"gs": Host("gs", f"{self.tag}-gs")}
        for h in range(1, k + 1):
            self.hosts[f"h{h}"] = Host(f"h{h}", f"{self.tag}-h{h}", addr=f"10.{net_octet}.{h}.2",
                                       vehicle_addr=f"10.{vehicle_octet}.{h}.2" if vehicle_links else None)
        self._gs_addr = {f"h{h}": f"10.{net_octet}.{h}.1" for h in range(1, k + 1)}
        self._gs_vehicle_addr = {f"h{h}": f"10.{vehicle_octet}.{h}.1" for h in range(1, k + 1)}
        self._made: list[str] = []

    @property
    def agent_hosts(self) -> list[str]:
        return [f"h{h}" for h in range(1, self.k + 1)]

    def gs_addr(self, host: str) -> str:
        """The ground station's address on the network link to `host`."""
        return self._gs_addr[host]

    def gs_vehicle_addr(self, host: str) -> str:
        """The ground station's address on the vehicle link to `host`."""
        return self._gs_vehicle_addr[host]

    # ------------------------------------------------------------ lifecycle

    def create(self) -> "NetnsLab":
        try:
            for h in self.hosts.values():
                _ip("netns", "add", h.ns)
                self._made.append(h.ns)
                _ip("-n", h.ns, "link", "set", "lo", "up")
            gs = self.hosts["gs"].ns
            for name in self.agent_hosts:
                h = self.hosts[name]
                links = [("net", self._gs_addr[name], h.addr)]
                if self.vehicle_links:
                    links.append(("veh", self._gs_vehicle_addr[name], h.vehicle_addr))
                for kind, a_gs, a_h in links:
                    gs_if, h_if = f"{kind}{name}", kind  # gs: neth1, vehh1; host side: net, veh
                    _ip("-n", gs, "link", "add", gs_if, "type", "veth", "peer", "name", h_if, "netns", h.ns)
                    _ip("-n", gs, "addr", "add", f"{a_gs}/30", "dev", gs_if)
                    _ip("-n", h.ns, "addr", "add", f"{a_h}/30", "dev", h_if)
                    _ip("-n", gs, "link", "set", gs_if, "up")
                    _ip("-n", h.ns, "link", "set", h_if, "up")
        except BaseException:
            self.destroy()
            raise
        return self

    def destroy(self) -> None:
        """SIGKILL whatever still runs in our namespaces, then delete them. Idempotent."""
        for ns in self._made:
            for pid in self.pids(ns):
                try:
                    os.kill(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        deadline = time.monotonic() + 5.0
        while any(self.pids(ns) for ns in self._made) and time.monotonic() < deadline:
            time.sleep(0.05)
        for ns in list(self._made):
            _ip("netns", "del", ns, check=False)
            self._made.remove(ns)

    def __enter__(self) -> "NetnsLab":
        return self.create()

    def __exit__(self, *exc) -> None:
        self.destroy()

    # ------------------------------------------------------------ use

    @staticmethod
    def pids(ns: str) -> list[int]:
        """Processes running in namespace `ns` (ours: only this lab starts processes there)."""
        r = _ip("netns", "pids", ns, check=False)
        return [int(x) for x in r.stdout.split()] if r.returncode == 0 else []

    def wrap(self, host: str, argv: list[str]) -> list[str]:
        """argv run inside `host`'s namespace (`ip netns exec` execs it: same pid, same signals)."""
        return ["ip", "netns", "exec", self.hosts[host].ns, *argv]

    def set_link(self, host: str, up: bool, kind: str = "net") -> None:
        """Take `host`'s network link (kind "net") or vehicle link ("veh") down or up."""
        _ip("-n", self.hosts[host].ns, "link", "set", kind, "up" if up else "down")

    def exec(self, host: str, *argv: str, timeout: float = 10.0) -> subprocess.CompletedProcess:
        """Run a short command inside `host` (diagnostics)."""
        return subprocess.run(self.wrap(host, list(argv)), capture_output=True, text=True, timeout=timeout)
