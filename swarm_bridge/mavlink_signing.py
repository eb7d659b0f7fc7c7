"""MAVLink 2 message signing as swarm-bridge uses it: per-vehicle keys, verify-then-advance, key files.

Used by both ends of every MAVLink link: the agent's `VehicleLink` and the SITL stub's codec
(`sitl.mav`). No pymavlink import here: it works on any dialect's `MAVLink` object.

Per-vehicle keys. A fleet shares ONE secret (the key file), and every vehicle's link is signed
with its own key derived from it and the vehicle's MAVLink system id:

    key(sysid) = HMAC-SHA256(fleet_secret, b"swarm-bridge mavlink key" || bytes([sysid]))   (32 bytes)

so a signed frame captured on one vehicle's link does not verify on another's (each vehicle also
keeps its own replay state). On a real autopilot the user sets exactly this derived key with
SETUP_SIGNING (MAVProxy `signing setup` with the key, QGroundControl, or `swarm-bridge signing
--signing-key-file F --sysid N`, which prints it): the autopilot needs no knowledge of the
derivation, and a leaked vehicle key does not expose the fleet secret or the other vehicles.

Accepting a signed frame (the MAVLink 2 signing specification's order):
  1. timestamp <= the last accepted one of its stream (link id, system id, component id): reject;
     a new stream more than one minute behind our own timestamp: reject;
  2. the signature (first 48 bits of SHA-256(key || header || payload || CRC || link id ||
     timestamp)) must match, compared in constant time;
  3. only then store the stream's timestamp and advance ours to max(ours, timestamp).
pymavlink's own `check_signature` stores the timestamp before step 2, so one forged frame with
the peer's stream id, the signed flag, a far-future timestamp and a garbage signature locks the
real peer out; `use_verified_signing(mav)` replaces it on one `MAVLink` object.

Key file: exactly 32 raw bytes, or 64 hexadecimal characters (surrounding whitespace allowed).
It must be a regular file; it is opened non-blocking (a FIFO never blocks) and read with a
bound (/dev/zero cannot exhaust memory).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import stat
import struct
import types

from swarm_bridge.errors import UserError

__all__ = ["KEY_LABEL", "derive_key", "read_key_file", "SigningKeyError", "check_signature",
           "use_verified_signing"]

KEY_LABEL = b"swarm-bridge mavlink key"
_KEY_FILE_MAX = 256  # bytes: a hex key with generous whitespace; anything longer is not a key
_NEW_STREAM_SLACK = 6_000_000  # 1 minute in 10 us units
_TIMESTAMP48 = struct.Struct("<IH")


class SigningKeyError(UserError):
    """The signing key file is unusable. str() is one line naming the file."""


def derive_key(fleet_secret: bytes, sysid: int) -> bytes:
    """The 32-byte signing key of system `sysid` (1..255) from the fleet secret (see module doc)."""
    if len(fleet_secret) != 32:
        raise SigningKeyError(f"fleet signing secret must be 32 bytes, got {len(fleet_secret)}")
    if not 1 <= int(sysid) <= 255:
        raise ValueError(f"MAVLink system id must be 1..255, got {sysid}")
    return hmac.new(bytes(fleet_secret), KEY_LABEL + bytes([int(sysid)]), hashlib.sha256).digest()


def read_key_file(path: str | os.PathLike, flag: str = "--signing-key-file") -> bytes:
    """A 32-byte key from a regular file: 32 raw bytes or 64 hex characters (+ whitespace)."""
    p = str(path)
    where = f"{flag} {p}"
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise SigningKeyError(f"{where}: cannot read signing key: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"{where}: signing key must be a regular file")
        if st.st_size > _KEY_FILE_MAX:
            raise SigningKeyError(f"{where}: signing key must be 32 raw bytes or 64 hex characters, "
                                  f"got {st.st_size} bytes")
        data = b""
        while len(data) <= _KEY_FILE_MAX:
            chunk = os.read(fd, _KEY_FILE_MAX + 1 - len(data))
            if not chunk:
                break
            data += chunk
    except OSError as e:
        raise SigningKeyError(f"{where}: cannot read signing key: {e.strerror or e}") from None
    finally:
        os.close(fd)
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64 and re.fullmatch(rb"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text.decode())
    raise SigningKeyError(f"{where}: signing key must be 32 raw bytes or 64 hex characters, got {len(data)} bytes")


def check_signature(mav, msgbuf, src_system: int, src_component: int) -> bool:
    """`MAVLink.check_signature` in the specification's order: verify, then advance (module doc).

    msgbuf: one whole signed frame (the 13-byte signature block at its end)."""
    sg = mav.signing
    link_id = msgbuf[-13]
    lo, hi = _TIMESTAMP48.unpack(bytes(msgbuf[-12:-6]))
    timestamp = lo | (hi << 32)
    stream = (link_id, src_system, src_component)
    last = sg.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False  # replayed or reordered
    elif timestamp + _NEW_STREAM_SLACK < sg.timestamp:
        return False  # a new stream that starts more than a minute in the past
    want = hashlib.sha256(bytes(sg.secret_key) + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(want, bytes(msgbuf[-6:])):
        return False
    sg.stream_timestamps[stream] = timestamp
    sg.timestamp = max(sg.timestamp, timestamp)
    return True


def use_verified_signing(mav):
    """Make one pymavlink `MAVLink` object check signatures with `check_signature`. -> mav."""
    mav.check_signature = types.MethodType(check_signature, mav)
    return mav

