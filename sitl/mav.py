"""The one place pymavlink is imported: MAVLink 2, `common` dialect, set once.

Everything in `sitl/` talks MAVLink through this module. It uses the generated dialect directly
(a `MAVLink` codec object per vehicle over raw sockets), never `mavutil` connections: they set
environment variables at import, sniff protocol versions and time out on the wall clock.

Per-datagram parsing: MAVLink over UDP carries whole frames, so each datagram is parsed on its
own (`Codec.parse_datagram`). A truncated frame or random bytes therefore cannot swallow the
next datagram's messages, as a stream parser's leftover partial header would.

Signing (`swarm_bridge.mavlink_signing`, shared with the agent's link): the key file holds the
fleet secret (32 raw bytes or 64 hex characters, a regular file, read with a bound); each vehicle
signs and verifies with its own key derived from it and its system id, and verifies a signature
before it advances the stream's timestamp.
"""

from __future__ import annotations

import hashlib
import struct
import time
from dataclasses import dataclass, field

from swarm_bridge.mavlink_signing import SigningKeyError, derive_key, use_verified_signing

from pymavlink.dialects.v20 import common as mavlink

try:  # the C CRC pymavlink itself uses when available
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except Exception:  # pragma: no cover - fall back to pymavlink's implementation
    def _mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
        c = mavlink.x25crc()
        c.crc = crc
        c.accumulate(data)
        return c.crc

__all__ = ["mavlink", "Codec", "ParseStats", "FastMsg", "SigningKeyError",
           "signing_timestamp_now", "FAST", "derive_key"]

_HDR2 = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid lo16, hi8


class FastMsg:
    """Pre-resolved layout of one message type for `Codec.encode_fast` (hot telemetry).

    Values are given in WIRE order (pymavlink's `ordered_fieldnames`, arrays flattened); for the
    messages in `FAST` wire order equals declaration order (checked here)."""

    def __init__(self, cls):
        self.cls = cls
        self.id = cls.id
        self.crc_extra = bytes([cls.crc_extra])
        self.payload = cls.unpacker  # struct.Struct of the full MAVLink 2 payload, wire order
        if list(cls.orders) != list(range(len(cls.orders))):
            raise ValueError(f"{cls.msgname}: wire order differs from declaration order")


def _rx_layout(cls) -> list[tuple[int, int]]:
    """Constructor arguments of `cls` from its unpacked wire tuple t, as pymavlink's decode
    builds them: per declared field (tip, L): t[tip] if L == 1, else list(t[tip:tip + L])."""
    if any(f.startswith("char") for f in cls.fieldtypes):
        raise ValueError(f"{cls.msgname}: char fields are not supported by the receive fast path")
    lengths = cls.lengths
    return [(sum(lengths[:o]), lengths[o]) for o in cls.orders]


# receive fast path (the hot setpoint inputs): msg id -> (class, crc_extra byte, payload size,
# constructor layout (see _rx_layout), True if no arrays (plain reorder))
_FAST_RX = {c.id: (c, bytes([c.crc_extra]), c.unpacker.size, _rx_layout(c), sum(c.lengths) == len(c.lengths))
            for c in (mavlink.MAVLink_set_position_target_local_ned_message, mavlink.MAVLink_set_attitude_target_message)}

FAST = {c.id: FastMsg(c) for c in (
    mavlink.MAVLink_attitude_message, mavlink.MAVLink_attitude_quaternion_message,
    mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_global_position_int_message)}

# 2015-01-01T00:00:00Z in Unix seconds: the MAVLink signing epoch (timestamps in 10 us units).
_SIGNING_EPOCH_UNIX = 1420070400


def signing_timestamp_now() -> int:
    """Current MAVLink signing timestamp: 10 us units since 2015-01-01 (wall clock, monotone use only)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX) * 100_000)


@dataclass
class ParseStats:
    """Counters of what a codec dropped. `bad` by reason: 'crc', 'signature', 'prefix', 'length',
    'truncated', 'other'."""

    messages: int = 0
    datagrams: int = 0
    bad: dict[str, int] = field(default_factory=dict)

    def count_bad(self, reason: str) -> None:
        self.bad[reason] = self.bad.get(reason, 0) + 1

    @property
    def bad_total(self) -> int:
        return sum(self.bad.values())


def _classify(reason: str) -> str:
    r = reason.lower()
    if "signature" in r:
        return "signature"
    if "crc" in r:
        return "crc"
    if "prefix" in r:
        return "prefix"
    if "length" in r or "unpack" in r:
        return "length"
    return "other"


class Codec:
    """MAVLink 2 encoder/decoder of one vehicle (or one client): own sequence numbers and signing.

    `secret_key`: this link's 32-byte key (a vehicle's: `derive_key(fleet_secret, sysid)`) ->
    outgoing messages are signed and incoming messages must carry a valid signature (unsigned
    or wrongly signed ones are dropped and counted as 'signature').
    """

    def __init__(self, system_id: int, component_id: int = 1, secret_key: bytes | None = None, link_id: int = 0):
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.stats = ParseStats()
        self._key = None if secret_key is None else bytes(secret_key)
        if secret_key is not None:
            if len(secret_key) != 32:
                raise SigningKeyError("signing key must be 32 bytes")
            s = self.mav.signing
            s.secret_key = bytes(secret_key)
            s.sign_outgoing = True
            s.link_id = link_id
            s.timestamp = signing_timestamp_now()
            s.allow_unsigned_callback = None  # nothing unsigned is accepted
            use_verified_signing(self.mav)  # verify the signature before advancing the stream timestamp

    @property
    def system_id(self) -> int:
        return self.mav.srcSystem

    def encode(self, msg) -> bytes:
        """Pack one message (advancing this codec's sequence number)."""
        mav = self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    def encode_fast(self, fm: FastMsg, *wire_values) -> bytes:
        """Pack one message from wire-ordered values; byte-identical to pymavlink's pack
        (MAVLink 2, trailing payload zeros truncated, CRC with crc_extra, optional signature)."""
        payload = fm.payload.pack(*wire_values)
        payload = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2: the first byte is never cut
        mav = self.mav
        key = self._key
        msg_id = fm.id
        body = _HDR2.pack(0xFD, len(payload), 1 if key is not None else 0, 0, mav.seq, mav.srcSystem,
                          mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16) + payload
        mav.seq = (mav.seq + 1) & 0xFF
        crc = _mcrf4xx(fm.crc_extra, _mcrf4xx(body[1:], 0xFFFF))
        frame = body + crc.to_bytes(2, "little")
        if key is not None:
            sg = mav.signing
            # signature = SHA-256(key + frame + link_id + timestamp48)[:6]
            frame += bytes([sg.link_id]) + sg.timestamp.to_bytes(6, "little")
            sg.timestamp += 1
            frame += hashlib.sha256(key + frame).digest()[:6]
        return frame

    @staticmethod
    def _parse_fast(data: bytes):
        """Every frame of `data` if all are unsigned MAVLink 2 frames of _FAST_RX types; "crc" if
        a single-frame datagram fails its CRC (dropped, as pymavlink drops it); None otherwise
        (pymavlink parses the datagram: also when one frame of several is corrupt, so the good
        ones are kept exactly as it keeps them)."""
        out = []
        k, n = 0, len(data)
        while k < n:
            if n - k < 12 or data[k] != 0xFD or data[k + 2] != 0:
                return None
            end = k + 12 + data[k + 1]
            if end > n:
                return None
            fr = _FAST_RX.get(data[k + 7] | (data[k + 8] << 8) | (data[k + 9] << 16))
            if fr is None:
                return None
            cls, extra, size, layout, flat = fr
            frame = data[k:end]
            if _mcrf4xx(extra, _mcrf4xx(frame[1:-2], 0xFFFF)) != (frame[-2] | (frame[-1] << 8)):
                return "crc" if k == 0 and end == n else None
            payload = frame[10:-2]
            if len(payload) < size:
                payload += bytes(size - len(payload))  # MAVLink 2 truncated trailing zeros
            t = cls.unpacker.unpack(payload[:size])
            if flat:
                m = cls(*[t[tip] for tip, _ in layout])
            else:
                m = cls(*[t[tip] if L == 1 else list(t[tip:tip + L]) for tip, L in layout])
            m._header = mavlink.MAVLink_header(cls.id, 0, frame[3], frame[1], frame[4], frame[5], frame[6])
            m._signed = False
            out.append(m)
            k = end
        return out if out else None

    def parse_datagram(self, data: bytes) -> list:
        """Decode every whole frame of one datagram; drop and count the rest. Never raises."""
        mav = self.mav
        st = self.stats
        st.datagrams += 1
        # Fast path: a datagram of unsigned setpoint frames only (the hot input: an agent sends
        # #84, or #84 + #82 back to back): the same checks as pymavlink's decode (length, CRC with
        # crc_extra), a third of the cost. Anything else goes to pymavlink whole.
        if self._key is None:
            fast = self._parse_fast(data)
            if fast is not None:
                if isinstance(fast, str):
                    st.count_bad(fast)
                    return []
                st.messages += len(fast)
                return fast
        # fresh parser state per datagram (see module docstring)
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        out = []
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception as e:  # robust_parsing should prevent this; a malformed frame must never crash
            st.count_bad(_classify(str(e)))
            return out
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                st.count_bad(_classify(getattr(m, "reason", "")))
            elif isinstance(m, mavlink.MAVLink_unknown):
                st.count_bad("unknown_id")
            else:
                out.append(m)
        if mav.buf_len() > 0:
            st.count_bad("truncated")
        st.messages += len(out)
        return out
