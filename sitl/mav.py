"""The one place `sitl/` imports pymavlink: MAVLink 2, the `common` dialect, a codec per vehicle.

Everything in `sitl/` talks MAVLink through this module. It uses the generated dialect directly
(a `MAVLink` codec object per vehicle over raw sockets), never `mavutil` connections: they read
environment variables, sniff protocol versions and time out on the wall clock. The hot frames are
packed and read by `swarm_bridge.mavlink_fast`, the framing shared with the agent's link.

Per-datagram parsing: MAVLink over UDP carries whole frames, so each datagram is parsed on its
own (`Codec.parse_datagram`). A truncated frame or random bytes therefore cannot swallow the
next datagram's messages, as a stream parser's leftover partial header would.

Signing (`swarm_bridge.mavlink_signing`, shared with the agent's link): the key file holds the
fleet secret (32 raw bytes or 64 hex characters, a regular file, read with a bound); each vehicle
signs and verifies with its own key derived from it and its system id, and verifies a signature
before it advances the stream's timestamp.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from swarm_bridge.mavlink_fast import (
    ALL_IDS, FastMsg, pack_frame, pack_frames, rx_record_class, sign_frame, split_frames)
from swarm_bridge.mavlink_signing import SigningKeyError, derive_key, use_verified_signing

__all__ = ["mavlink", "Codec", "ParseStats", "FastMsg", "SigningKeyError", "signing_timestamp_now", "FAST", "derive_key"]

# receive fast path (the hot setpoint inputs): msg id -> (payload struct, crc_extra byte) for
# split_frames, and msg id -> the record type its frames are read into (rx_record_class)
_RX_CLASSES = (mavlink.MAVLink_set_position_target_local_ned_message, mavlink.MAVLink_set_attitude_target_message)
_FAST_RX = {c.id: (c.unpacker, bytes((c.crc_extra,))) for c in _RX_CLASSES}
_RX_RECORD = {c.id: rx_record_class(c) for c in _RX_CLASSES}
_new_tuple = tuple.__new__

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
        self._incompat = 0 if secret_key is None else 1  # MAVLINK_IFLAG_SIGNED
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
        (`mavlink_fast.pack_frame`, signed with this codec's key and stream timestamp)."""
        mav = self.mav
        frame = pack_frame(fm.id, fm.payload.pack(*wire_values), mav.seq, mav.srcSystem, mav.srcComponent,
                           self._incompat)
        mav.seq = (mav.seq + 1) & 0xFF
        key = self._key
        if key is not None:
            sg = mav.signing
            frame = sign_frame(frame, key, sg.link_id, sg.timestamp)
            sg.timestamp += 1
        return frame

    @staticmethod
    def encode_fast_many(fm: FastMsg, payloads, codecs: list) -> list[bytes]:
        """codecs[k].encode_fast(fm, *payloads[k]) for every k, from the records `payloads` (m,)
        of fm.dtype (wire values); unsigned codecs' frames are packed in one pack_frames call."""
        mavs = [c.mav for c in codecs]
        compids = {m.srcComponent for m in mavs}
        if len(compids) != 1 or any(c._key is not None for c in codecs):  # signed: per codec
            return [c.encode_fast(fm, *row) for c, row in zip(codecs, payloads.tolist())]
        frames = pack_frames(fm.id, payloads, [m.seq for m in mavs], [m.srcSystem for m in mavs], compids.pop())
        for m in mavs:
            m.seq = (m.seq + 1) & 0xFF
        return frames

    @staticmethod
    def _parse_fast(data: bytes):
        """Every frame of `data` if all are unsigned MAVLink 2 frames of _FAST_RX types, as
        records (`mavlink_fast.rx_record_class`: the fields and header pymavlink's decode gives);
        "crc" if a single-frame datagram fails its CRC (dropped, as pymavlink drops it); None
        otherwise (pymavlink parses the datagram: also when one frame of several is corrupt, so
        the good ones are kept exactly as it keeps them)."""
        starts: list[int] = []
        fast, rest, bad = split_frames(data, ALL_IDS, _FAST_RX, starts)
        if rest:
            return None
        if bad:
            return "crc" if bad == 1 and not fast else None
        if len(fast) == 1:  # the common datagram: one #84
            (msg_id, sysid, compid, fields), = fast
            return [_new_tuple(_RX_RECORD[msg_id], fields + (data[4], sysid, compid))]
        if not fast:
            return None
        return [_new_tuple(_RX_RECORD[msg_id], fields + (data[k + 4], sysid, compid))
                for (msg_id, sysid, compid, fields), k in zip(fast, starts)]

    def parse_datagram(self, data: bytes) -> list:
        """Decode every whole frame of one datagram; drop and count the rest. Never raises."""
        mav = self.mav
        st = self.stats
        st.datagrams += 1
        # Fast path: a datagram of unsigned setpoint frames only (the hot input: an agent sends
        # #84, or #84 + #82 back to back): the same checks as pymavlink's decode (length, CRC with
        # crc_extra), read into records (no message objects). Anything else goes to pymavlink whole.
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
