"""`swarm-bridge signing`: the per-vehicle MAVLink 2 signing keys of a fleet secret.

    swarm-bridge signing --signing-key-file F --sysid N [N ...]

Prints one line per system id: `sysid N key <64 hex>`, the 32-byte key
HMAC-SHA256(secret, b"swarm-bridge mavlink key" || N) that `swarm-sitl --signing-key-file F` and
`swarm-bridge agent --signing-key-file F` use for vehicle N. On a real autopilot, set this key
with SETUP_SIGNING (MAVLink #256) over a trusted link (docs/security.md).
"""

from __future__ import annotations

from ..cli_args import Parser, integer
from ..mavlink_signing import derive_key, read_key_file


def main(argv: list[str]) -> int:
    p = Parser(prog="swarm-bridge signing", description=__doc__.split("\n\n")[0])
    p.add_argument("--signing-key-file", required=True, metavar="F", help="the fleet secret: 32 raw bytes or 64 hex chars")
    p.add_argument("--sysid", type=integer(1, 255), nargs="+", required=True, metavar="N",
                   help="MAVLink system ids (vehicle i of a rehearsal is system i + 1)")
    args = p.parse_args(argv)
    secret = read_key_file(args.signing_key_file)
    for s in args.sysid:
        print(f"sysid {s} key {derive_key(secret, s).hex()}")
    return 0
