"""Bus security: per-run credentials, per-role zenoh configs, access control (who publishes what).

The rehearsal's bus is a zenoh router (the hub) that every process reaches as a client. It is
authenticated and access-controlled by default:

- **Mutual TLS** (`tls/` endpoints, `transport/link/tls/enable_mtls`): a fresh CA is made for
  each run (`RunCredentials.make`), and one certificate per process, whose common name is its
  role (`agent-3`, `sensors`, `recorder`, `monitor`, `router`). A client without a certificate
  signed by this run's CA cannot open a session; a plain `tcp/` client finds no listener.
- **Access control** (`access_control`, enforced by the router on every message it receives):
  the subject of a session is its certificate's common name (or, with `auth="usrpwd"`, its user
  name); `acl(run_id, n)` lets each role put only its own keys (`role_grants`). A denied put is
  dropped by the router: no subscriber, local or remote, ever sees it.

Roles and what they may publish (all under `sb/<run>/`; every role may subscribe, query and
watch liveliness anywhere under the prefix, and receives what the router forwards):

    agent-<i>   agent/<i>/share, agent/<i>/state, agent/<i>/event; token alive/agent/<i>
    agents-<a>-<b>  a process hosting agents a..b (swarm_bridge.agent.host): exactly what
                agent-a ... agent-b may, no more
    sensors     clock, agent/*/camera, agent/*/range, agent/*/pose, event/sitl, event/sensors;
                tokens alive/sitl, alive/sensors; the formation queryable (declare + reply)
    recorder    event/recorder; token alive/recorder
    monitor     metrics, event/rehearsal, event/monitor; the formation queryable
    router      the hub (its own puts are local); a router linked to it may forward anything
                under the prefix (it enforces the same rules on its own clients)

Typical use (the rehearsal does this; a multi-host set-up writes the same files once and copies
each process's directory to its machine):

    creds = RunCredentials.make(run_dir / "bus", run_id, roles(n), hosts=("127.0.0.1",))
    hub = open_session("router", listen=["tls/127.0.0.1:7447"],
                       overrides=router_overrides(creds, run_id, n))
    path = write_client_config(creds, "agent-3", run_dir / "bus" / "agent-3.json5")
    # child: swarm-bridge agent ... --zenoh-connect tls/127.0.0.1:7447 --zenoh-config PATH

Private keys are written 0600 in 0700 directories; the CA's key is kept only by the process
that made the credentials (`RunCredentials.ca_key_path`), never handed to a client.
"""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from . import keys

__all__ = [
    "AUTH_MODES", "ROUTER", "SENSORS", "RECORDER", "MONITOR", "agent_role", "host_role", "roles", "role_grants",
    "Identity", "RunCredentials", "acl", "router_overrides", "client_overrides", "write_client_config",
    "nest", "SecurityError", "write_fleet",
]

AUTH_MODES = ("mtls", "usrpwd", "none")
ROUTER, SENSORS, RECORDER, MONITOR = "router", "sensors", "recorder", "monitor"

# every zenoh 1.x ACL message type
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_READ_MESSAGES = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]


_NO_USRPWD = {"user": None, "password": None, "dictionary_file": None}


class SecurityError(ValueError):
    """Credentials cannot be made or used (bad role, unwritable directory, missing package)."""


def agent_role(i: int) -> str:
    """The role (and certificate common name / user name) of agent i."""
    return f"agent-{int(i)}"


def host_role(ids: Sequence[int]) -> str:
    """The role of one process hosting agents `ids` (consecutive, as the rehearsal groups them)."""
    ids = sorted(int(i) for i in ids)
    if not ids or ids != list(range(ids[0], ids[0] + len(ids))):
        raise SecurityError(f"agent host role: ids must be consecutive, got {ids}")
    return f"agents-{ids[0]}-{ids[-1]}"


def _host_ids(role: str) -> range | None:
    """agents-<a>-<b> -> range(a, b + 1); None if `role` is not one."""
    if not role.startswith("agents-"):
        return None
    a, sep, b = role[7:].partition("-")
    if not (sep and a.isdigit() and b.isdigit() and int(a) <= int(b)):
        return None
    return range(int(a), int(b) + 1)


def roles(n: int, *, monitor: bool = True) -> list[str]:
    """Every role of an n-vehicle swarm: router, sensors, recorder, [monitor], agent-0..n-1."""
    return [ROUTER, SENSORS, RECORDER] + ([MONITOR] if monitor else []) + [agent_role(i) for i in range(n)]


def role_grants(run_id: str, role: str) -> list[tuple[list[str], list[str]]]:
    """What `role` may send into the bus besides reading: [(zenoh ACL messages, key exprs)].

    The router role may send everything under the run's prefix: another router linked to this
    one (several machines, one router each) forwards its own clients' messages, which it has
    checked against the same rules."""
    keys.check_run_id(run_id)
    if role.startswith("agent-") and role[6:].isdigit():
        i = int(role[6:])
        return [(["put"], [keys.share(run_id, i), keys.state(run_id, i), keys.event(run_id, i)]),
                (["liveliness_token"], [keys.alive_agent(run_id, i)])]
    hosted = _host_ids(role)
    if hosted is not None:  # the union of its agents' grants
        grants = [role_grants(run_id, agent_role(i)) for i in hosted]
        return [(["put"], [k for g in grants for k in g[0][1]]), (["liveliness_token"], [k for g in grants for k in g[1][1]])]
    if role == SENSORS:  # the SITL's sensors, or the ground-station `swarm-bridge sensors`
        p = keys.prefix(run_id)
        return [(["put"], [keys.clock(run_id), keys.camera(run_id, "*"), keys.range_(run_id, "*"),
                           f"{p}/agent/*/pose", keys.source_event(run_id, "sitl"),
                           keys.source_event(run_id, "sensors")]),
                (["liveliness_token"], [keys.alive_sitl(run_id), f"{p}/alive/sensors"]),
                (["declare_queryable", "reply"], [keys.formation(run_id)])]
    if role == RECORDER:
        return [(["put"], [keys.source_event(run_id, "recorder")]),
                (["liveliness_token"], [keys.alive_recorder(run_id)])]
    if role == MONITOR:
        return [(["put"], [keys.metrics(run_id), keys.source_event(run_id, "rehearsal"),
                           keys.source_event(run_id, "monitor")]),
                (["declare_queryable", "reply"], [keys.formation(run_id)])]
    if role == ROUTER:
        return [(list(_ALL_MESSAGES), [f"{keys.prefix(run_id)}/**"])]
    if role.startswith(f"{ROUTER}-") and len(role) > len(ROUTER) + 1:
        return []  # one agent host's router: its rights are its agents' (swarm_bridge.bus.router_links)
    raise SecurityError(f"bus role {role!r}: one of router, sensors, recorder, monitor, agent-<i>, agents-<a>-<b>")


def acl(run_id: str, subjects: dict[str, Sequence[str]], *, by: str = "cert_common_names") -> dict:
    """The router's `access_control` section: default deny; every known subject may read under
    `sb/<run>/` and receive everything the router forwards there; each role may send only its
    `role_grants`. subjects: {role: [common names or user names of that role]}; by:
    "cert_common_names" (mTLS) or "usernames" (usrpwd). Keys outside the run are denied."""
    if by not in ("cert_common_names", "usernames"):
        raise SecurityError(f"acl subjects by {by!r}: cert_common_names or usernames")
    everything = f"{keys.prefix(run_id)}/**"
    everyone = sorted({name for names in subjects.values() for name in names})
    rules = [
        {"id": "receive", "permission": "allow", "flows": ["egress"], "messages": list(_ALL_MESSAGES),
         "key_exprs": [everything]},
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": list(_READ_MESSAGES),
         "key_exprs": [everything]},
    ]
    subj = [{"id": "everyone", by: everyone}]
    policies = [{"rules": ["receive", "read"], "subjects": ["everyone"]}]
    for role, names in subjects.items():
        grants = role_grants(run_id, role)
        if not grants or not names:
            continue
        ids = []
        for k, (messages, exprs) in enumerate(grants):
            rid = f"{role}-{k}"
            rules.append({"id": rid, "permission": "allow", "flows": ["ingress"], "messages": messages,
                          "key_exprs": exprs})
            ids.append(rid)
        subj.append({"id": role, by: list(names)})
        policies.append({"rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subj, "policies": policies}


# ------------------------------------------------------------------ credentials

@dataclass(frozen=True)
class Identity:
    """One process's credentials: its role, certificate and key (PEM files), or user/password."""

    role: str
    cert_path: Path | None = None
    key_path: Path | None = None
    user: str | None = None
    password: str | None = None


@dataclass
class RunCredentials:
    """One run's trust root and every role's identity, in `directory`.

    auth "mtls": `ca.pem` (the run's CA certificate; its key in `ca.key`), `<role>.pem` and
    `<role>.key` per role (EC P-256, valid `valid_days` days); the router's certificate names
    `hosts` (IP addresses or DNS names the clients connect to) as subject alternative names.
    auth "usrpwd": one random password per role and the router's `users.txt` dictionary
    (`user:password` lines), no TLS (passwords cross the link in the clear: loopback only).
    """

    directory: Path
    run_id: str
    auth: str
    ca_path: Path | None = None
    ca_key_path: Path | None = None
    dictionary_path: Path | None = None
    identities: dict[str, Identity] = field(default_factory=dict)

    @classmethod
    def make(cls, directory: str | os.PathLike, run_id: str, role_names: Iterable[str], *,
             auth: str = "mtls", hosts: Sequence[str] = ("127.0.0.1", "localhost"),
             valid_days: float = 7.0) -> "RunCredentials":
        """Make a fresh CA (or passwords) and one identity per role in `directory` (created 0700)."""
        if auth not in ("mtls", "usrpwd"):
            raise SecurityError(f"bus auth {auth!r}: mtls or usrpwd")
        keys.check_run_id(run_id)
        names = list(dict.fromkeys(role_names))
        for r in names:
            role_grants(run_id, r)  # validates the role name
        d = Path(directory)
        try:
            d.mkdir(parents=True, exist_ok=True)
            os.chmod(d, 0o700)
        except OSError as e:
            raise SecurityError(f"bus credentials directory {d}: {e.strerror or e}") from None
        creds = cls(d, run_id, auth)
        if auth == "usrpwd":
            lines = []
            for r in names:
                pw = secrets.token_urlsafe(24)
                creds.identities[r] = Identity(r, user=r, password=pw)
                lines.append(f"{r}:{pw}")
            creds.dictionary_path = _write_private(d / "users.txt", ("\n".join(lines) + "\n").encode())
            return creds
        _make_pki(creds, names, list(hosts), valid_days)
        return creds

    def identity(self, role: str) -> Identity:
        try:
            return self.identities[role]
        except KeyError:
            raise SecurityError(f"no bus credentials for role {role!r}") from None

    def subjects(self) -> dict[str, list[str]]:
        """{role: [its subject name]} for `acl` (common name = user name = role)."""
        return {r: [r] for r in self.identities}

    @property
    def scheme(self) -> str:
        """Endpoint protocol of this auth: `tls` or `tcp`."""
        return "tls" if self.auth == "mtls" else "tcp"


def _write_private(path: Path, data: bytes) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    return path


def _make_pki(creds: RunCredentials, names: list[str], hosts: list[str], valid_days: float) -> None:
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - a declared dependency
        raise SecurityError("mutual TLS needs the `cryptography` package (pip install cryptography)") from None

    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=10), now + datetime.timedelta(days=valid_days)

    def name(cn: str):
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "swarm-bridge"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(k) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"swarm-bridge run {creds.run_id} CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    d = creds.directory
    creds.ca_path = d / "ca.pem"
    creds.ca_path.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    creds.ca_key_path = _write_private(d / "ca.key", pem_key(ca_key))
    sans = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    for role in names:
        k = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder().subject_name(name(role)).issuer_name(ca_name).public_key(k.public_key())
             .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                            critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
        if sans:  # every certificate can serve (a router, or a peer that listens), so each names the hosts
            b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        cp, kp = d / f"{role}.pem", d / f"{role}.key"
        cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(kp, pem_key(k))
        creds.identities[role] = Identity(role, cert_path=cp, key_path=kp)


# ------------------------------------------------------------------ zenoh configs

def _tls(creds: RunCredentials, ident: Identity, listen: bool) -> dict:
    t = {"root_ca_certificate": str(creds.ca_path), "enable_mtls": True,
         "connect_private_key": str(ident.key_path), "connect_certificate": str(ident.cert_path)}
    if listen:
        t.update(listen_private_key=str(ident.key_path), listen_certificate=str(ident.cert_path))
    return t


def router_overrides(creds: RunCredentials, n: int | None = None, *, acl_enabled: bool = True) -> dict:
    """`zenoh_config(overrides=...)` for the hub (router role): its TLS server identity (or the
    password dictionary), only `tls`/`tcp` links, and the run's access control. n is unused by
    the rules (agent roles come from the credentials) and kept for callers that know it."""
    ident = creds.identity(ROUTER)
    out: dict = {}
    if creds.auth == "mtls":
        out["transport/link/tls"] = _tls(creds, ident, listen=True)
        out["transport/link/protocols"] = ["tls"]
        out["transport/auth/usrpwd"] = dict(_NO_USRPWD)  # the run's own auth replaces a base file's
        by = "cert_common_names"
    else:
        out["transport/auth/usrpwd"] = {"user": ident.user, "password": ident.password,
                                        "dictionary_file": str(creds.dictionary_path)}
        out["transport/link/protocols"] = ["tcp"]
        by = "usernames"
    if acl_enabled:
        out["access_control"] = acl(creds.run_id, creds.subjects(), by=by)
    return out


def client_overrides(creds: RunCredentials, role: str) -> dict:
    """`zenoh_config(overrides=...)` for a client of the hub with `role`'s identity (mode client)."""
    ident = creds.identity(role)
    out: dict = {"mode": "client", "listen/endpoints": []}  # a client listens nowhere
    if creds.auth == "mtls":
        out["transport/link/tls"] = _tls(creds, ident, listen=False)
        out["transport/auth/usrpwd"] = dict(_NO_USRPWD)
    else:
        out["transport/auth/usrpwd"] = {"user": ident.user, "password": ident.password}
    return out


def nest(flat: dict) -> dict:
    """{"a/b/c": v} -> {"a": {"b": {"c": v}}} (zenoh config paths to a json5 document)."""
    doc: dict = {}
    for path, value in flat.items():
        parts = path.split("/")
        node = doc
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return doc


def write_client_config(creds: RunCredentials, role: str, path: str | os.PathLike,
                        base_config: str | os.PathLike | None = None,
                        connect: Sequence[str] = ()) -> Path:
    """Write `role`'s zenoh config (mode client, its identity, optional connect endpoints) to
    `path` (0600: it names a private key or holds a password). base_config: a user's json5
    file loaded first (its other settings kept; mode, TLS identity and auth are replaced)."""
    flat = client_overrides(creds, role)
    if connect:
        flat["connect/endpoints"] = list(connect)
    if base_config is not None:
        from .session import zenoh_config

        text = str(zenoh_config(config_file=base_config, overrides=flat))
    else:
        text = json.dumps(nest(flat), indent=1)
    return _write_private(Path(path), text.encode())


def write_fleet(directory: str | os.PathLike, run_id: str, n: int, hosts: Sequence[str], *, port: int = 7447,
                auth: str = "mtls", install_dir: str | os.PathLike | None = None,
                valid_days: float = 30.0) -> dict[str, Path]:
    """Credentials and every process's zenoh config for a deployment across machines.

    Writes into `directory`: the run's CA (or password dictionary), one identity per role of an
    n-vehicle swarm, `router.json5` (mode router, listening on `<scheme>/0.0.0.0:port`, the
    access control) and `<role>.json5` for every other role (mode client, connecting to
    `<scheme>/hosts[0]:port`). hosts: the router's addresses / DNS names as the clients reach it
    (all go into its certificate). install_dir: where the files will be on the target machines
    (the configs name files by absolute path; default: `directory` itself). Returns
    {role: config path}. Copy to each machine only its own role's files plus `ca.pem`.
    """
    if not hosts:
        raise SecurityError("write_fleet: give at least one router host (address or DNS name)")
    d = Path(directory).resolve()
    creds = RunCredentials.make(d, run_id, roles(n), auth=auth, hosts=hosts, valid_days=valid_days)
    there = Path(install_dir) if install_dir is not None else d

    def moved(p: Path | None) -> Path | None:
        return None if p is None else there / p.name

    placed = RunCredentials(there, run_id, auth, ca_path=moved(creds.ca_path),
                            dictionary_path=moved(creds.dictionary_path),
                            identities={r: dataclasses.replace(i, cert_path=moved(i.cert_path), key_path=moved(i.key_path))
                                        for r, i in creds.identities.items()})
    router = router_overrides(placed)
    router.update({"mode": "router", "listen/endpoints": [f"{creds.scheme}/0.0.0.0:{int(port)}"],
                   "scouting/multicast/enabled": False, "scouting/gossip/enabled": False})
    out = {ROUTER: _write_private(d / "router.json5", json.dumps(nest(router), indent=1).encode())}
    connect = [f"{creds.scheme}/{hosts[0]}:{int(port)}"]
    for r in placed.identities:
        if r != ROUTER:
            out[r] = write_client_config(placed, r, d / f"{r}.json5", connect=connect)
    return out
