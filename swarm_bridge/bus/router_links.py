"""Credentials and access control for a tree of routers: a ground station and k agent hosts.

swarm_bridge.bus.security secures one router and its clients (mutual TLS from a per-run CA,
one certificate per process, the router's access control). Across hosts every machine has a
router (swarm_bridge.multihost), and the links between routers are secured the same way:

- one CA per run; the ground station's router has the `router` identity, agent host h's router
  the `router-<h>` identity, every process its role's (`agent-<i>`, `sensors`, `recorder`,
  `monitor`). Every certificate names the addresses it is reached at (127.0.0.1 and the ground
  station's address on every network link), so a router serves and connects with the same one.
- the ground station's router enforces each role's publish rights on its own clients and, on
  the link from `router-<h>`, exactly the union of the rights of h's agents: a host cannot put
  on another host's agents' keys, nor on the sensors', monitor's or recorder's.
- agent host h's router enforces the rights of its own agents (`agent-<i>` for i on h) and
  takes from the ground station's router (`router`) whatever it forwards under `sb/<run>/`
  (already checked at the ground station's ingress).

`write_tree(directory, run_id, n, placement, gs_addresses)` writes it all: credentials, one
router config per host (TLS identity, `tls` links only, its access control: pass it with
`swarm-bridge router --config`) and one client config per process (`--zenoh-config`). Endpoints
then use `tls/` instead of `tcp/`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from . import security

__all__ = ["host_router_role", "write_tree", "TreeConfigs"]


def host_router_role(host: str) -> str:
    """The identity (certificate common name) of agent host `host`'s router."""
    return f"{security.ROUTER}-{host}"


def _grants_rules(run_id: str, role: str, ids: Sequence[int], tag: str) -> list[dict]:
    """ACL rules (ingress) allowing what the agents `ids` may send, for the subject `role`."""
    rules = []
    for i in ids:
        for k, (messages, exprs) in enumerate(security.role_grants(run_id, security.agent_role(i))):
            rules.append({"id": f"{tag}-{i}-{k}", "permission": "allow", "flows": ["ingress"],
                          "messages": messages, "key_exprs": exprs})
    return rules


def _add_policy(acl: dict, subject: str, rules: list[dict]) -> None:
    acl["rules"].extend(rules)
    acl["subjects"].append({"id": subject, "cert_common_names": [subject]})
    acl["policies"].append({"rules": [r["id"] for r in rules], "subjects": [subject]})
    for s in acl["subjects"]:  # everyone may read and receive
        if s["id"] == "everyone" and subject not in s["cert_common_names"]:
            s["cert_common_names"].append(subject)


def _tls(creds: security.RunCredentials, role: str) -> dict:
    ident = creds.identity(role)
    return {"root_ca_certificate": str(creds.ca_path), "enable_mtls": True,
            "listen_private_key": str(ident.key_path), "listen_certificate": str(ident.cert_path),
            "connect_private_key": str(ident.key_path), "connect_certificate": str(ident.cert_path)}


class TreeConfigs(dict):
    """{role: config path}; `.router[host]` the router config of each host ("gs", "h1", ...)."""

    router: dict[str, Path]


def write_tree(directory: str | Path, run_id: str, n: int, placement: dict[str, list[int]],
               gs_addresses: Sequence[str]) -> TreeConfigs:
    """Credentials, router configs and client configs for a ground station + agent hosts.

    placement: {agent host: [agent ids]}; gs_addresses: where the agent hosts reach the ground
    station's router. -> TreeConfigs {client role: path} with `.router = {host: path}`."""
    d = Path(directory)
    role_names = security.roles(n) + [host_router_role(h) for h in placement]
    creds = security.RunCredentials.make(d, run_id, role_names,
                                         hosts=["127.0.0.1", "localhost", *gs_addresses])
    out = TreeConfigs()
    out.router = {}
    # the ground station: its clients' rights as on one host, plus each host router's agents
    subjects = {r: [r] for r in creds.identities if r != security.ROUTER and not r.startswith(f"{security.ROUTER}-")}
    gs_acl = security.acl(run_id, subjects)
    for h, ids in placement.items():
        _add_policy(gs_acl, host_router_role(h), _grants_rules(run_id, host_router_role(h), ids, f"via-{h}"))
    out.router["gs"] = _write(d / "router-gs.json5", {"transport/link/tls": _tls(creds, security.ROUTER),
                                                     "transport/link/protocols": ["tls"], "access_control": gs_acl})
    for h, ids in placement.items():
        # its agents' rights, and the ground station's router (`router`) forwards anything of the run
        acl = security.acl(run_id, {security.ROUTER: [security.ROUTER],
                                    **{security.agent_role(i): [security.agent_role(i)] for i in ids}})
        out.router[h] = _write(d / f"router-{h}.json5", {"transport/link/tls": _tls(creds, host_router_role(h)),
                                                        "transport/link/protocols": ["tls"], "access_control": acl})
    for r in subjects:
        out[r] = security.write_client_config(creds, r, d / f"{r}.json5")
    return out


def _write(path: Path, flat: dict) -> Path:
    return security._write_private(path, json.dumps(security.nest(flat), indent=1).encode())
