"""MAVLink 2 framing without pymavlink's objects: the one framer and frame reader of both sides.

The hot frames go through here: the agent's SET_POSITION_TARGET_LOCAL_NED (#84) and
SET_ATTITUDE_TARGET (#82) each tick and the telemetry it reads (#31, #32); the SITL stub's
telemetry (`FastMsg`, signed or not) and the setpoints it reads. pymavlink builds a message
object, a header object and a CRC object for each frame and walks a parser state machine for each
one it reads; here a frame is one struct pack or unpack and one CRC call.

Frame (MAVLink 2): magic 0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid
(3 bytes LE), payload (trailing zero bytes stripped, the first never), CRC-16/MCRF4XX over bytes
1.. of the header and the payload, then the message's crc_extra byte; signed (incompat bit 0):
link id, 48-bit timestamp, 48-bit signature. Sent frames are byte for byte what pymavlink's
`pack()` gives (tests/test_mavlink_fast.py, tests/test_sitl_protocol.py check it). Checking
signatures on receipt stays with pymavlink (`mavlink_signing.check_signature`: verified before
the stream timestamp advances); so do MAVLink 1 frames and every other message.
"""

from __future__ import annotations

import hashlib
import operator
import re
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

try:  # pymavlink's own fast CRC (a dependency of pymavlink)
    from fastcrc.crc16 import mcrf4xx as crc16
except ImportError:  # pragma: no cover - the slow path still works
    def crc16(data: bytes, crc: int = 0xFFFF) -> int:
        for b in data:
            tmp = b ^ (crc & 0xFF)
            tmp = (tmp ^ (tmp << 4)) & 0xFF
            crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
        return crc & 0xFFFF

__all__ = ["FAST_RX", "FastMsg", "ALL_IDS", "crc16", "pack_frame", "pack_frames", "payload_dtype", "sign_frame",
           "frame_of", "payload_84", "payload_82", "split_frames",
           "rx_record_class"]

# the header after the magic byte: len, incompat, compat, seq, sysid, compid, msgid (lo 16, hi 8); the
# CRC covers exactly these bytes, the payload and the crc_extra byte, so it is one call over one buffer
_HEADER_AFTER_MAGIC = struct.Struct("<BBBBBBHB")
_CRC = struct.Struct("<H")
_SP84 = mavlink.MAVLink_set_position_target_local_ned_message
_SP82 = mavlink.MAVLink_set_attitude_target_message
CRC_EXTRA = {msg_id: bytes((cls.crc_extra,)) for msg_id, cls in mavlink.mavlink_map.items()}

# messages the agent's link reads here: msg id -> (payload struct, crc_extra byte)
FAST_RX = {m.id: (m.unpacker, CRC_EXTRA[m.id]) for m in (mavlink.MAVLink_attitude_quaternion_message,
                                                           mavlink.MAVLink_local_position_ned_message)}


class _AllIds:
    """`wanted` for split_frames that keeps every frame it does not decode itself."""

    def __contains__(self, msg_id) -> bool:
        return True


ALL_IDS = _AllIds()


def pack_frame(msg_id: int, payload: bytes, seq: int, sysid: int, compid: int, incompat: int = 0) -> bytes:
    """One MAVLink 2 frame of `payload` (full length; trailing zeros are stripped). `incompat` 1:
    the signed flag (append the signature with `sign_frame`)."""
    body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2: the first byte is never cut
    covered = _HEADER_AFTER_MAGIC.pack(len(body), incompat, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16) + body
    return b"\xfd" + covered + _CRC.pack(crc16(covered + CRC_EXTRA[msg_id]))


_NP_CODE = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
            "f": "<f4", "d": "<f8"}


def payload_dtype(unpacker: struct.Struct) -> np.dtype:
    """The packed numpy record of a payload struct (little-endian, wire order, arrays flattened):
    one field `v<k>` per wire value, so a record's bytes are unpacker.pack(*values)'s."""
    fmt = unpacker.format.lstrip("<")
    codes = [c for num, c in re.findall(r"(\d*)([a-zA-Z])", fmt) for _ in range(int(num) if num else 1)]
    dt = np.dtype([(f"v{k}", _NP_CODE[c]) for k, c in enumerate(codes)])
    if dt.itemsize != unpacker.size:
        raise ValueError(f"payload {unpacker.format!r}: unsupported layout")
    return dt


def pack_frames(msg_id: int, payloads: np.ndarray, seqs: list, sysids: list, compid: int) -> list[bytes]:
    """pack_frame(msg_id, payloads[k].tobytes(), seqs[k], sysids[k], compid) (unsigned) for every
    record of `payloads` (m,) (payload_dtype of the message), byte for byte: the trailing zeros of
    all payloads are found at once, and each frame costs one header pack and one CRC call."""
    m = len(payloads)
    L = payloads.dtype.itemsize
    u8 = payloads.view(np.uint8).reshape(m, L)
    nz = u8 != 0
    # MAVLink 2 truncation: up to the last nonzero byte, the first byte never cut
    length = np.where(nz.any(axis=1), L - np.argmax(nz[:, ::-1], axis=1), 1).tolist()
    raw = payloads.tobytes()
    extra = CRC_EXTRA[msg_id]
    lo, hi = msg_id & 0xFFFF, msg_id >> 16
    head, crc = _HEADER_AFTER_MAGIC.pack, _CRC.pack
    out = []
    for k in range(m):
        n = length[k]
        covered = head(n, 0, 0, seqs[k], sysids[k], compid, lo, hi) + raw[k * L:k * L + n]
        out.append(b"\xfd" + covered + crc(crc16(covered + extra)))
    return out


def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """A frame packed with incompat = 1, signed: + link_id, timestamp (48 bits, 10 us units since
    2015-01-01), signature = SHA-256(key + frame + link_id + timestamp)[:6]."""
    frame += bytes((link_id,)) + timestamp.to_bytes(6, "little")
    return frame + hashlib.sha256(key + frame).digest()[:6]


class FastMsg:
    """Pre-resolved layout of one message type for packing from wire-ordered values (hot telemetry).

    Values are given in WIRE order (pymavlink's `ordered_fieldnames`, arrays flattened); for the
    messages used this way wire order equals declaration order (checked here)."""

    def __init__(self, cls):
        self.cls = cls
        self.id = cls.id
        self.crc_extra = CRC_EXTRA[cls.id]
        self.payload = cls.unpacker  # struct.Struct of the full MAVLink 2 payload, wire order
        self.dtype = payload_dtype(cls.unpacker)  # the same payload as a numpy record (pack_frames)
        if list(cls.orders) != list(range(len(cls.orders))):
            raise ValueError(f"{cls.msgname}: wire order differs from declaration order")


def payload_84(time_boot_ms: int, target_system: int, target_component: int, coordinate_frame: int, type_mask: int,
               x: float, y: float, z: float, vx: float, vy: float, vz: float, yaw_rate: float) -> bytes:
    """The full payload of #84 SET_POSITION_TARGET_LOCAL_NED (afx, afy, afz, yaw sent as 0)."""
    return _SP84.unpacker.pack(time_boot_ms, x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, yaw_rate, type_mask,
                               target_system, target_component, coordinate_frame)


def payload_82(time_boot_ms: int, target_system: int, target_component: int, type_mask: int, q, roll_rate: float,
               pitch_rate: float, yaw_rate: float, thrust: float) -> bytes:
    """The full payload of #82 SET_ATTITUDE_TARGET (q: w, x, y, z)."""
    return _SP82.unpacker.pack(time_boot_ms, q[0], q[1], q[2], q[3], roll_rate, pitch_rate, yaw_rate, thrust,
                               target_system, target_component, type_mask)


def frame_of(msg, seq: int, sysid: int, compid: int) -> bytes | None:
    """The unsigned frame of a #84 or #82 message object (as setpoint_messages builds them), else None."""
    if type(msg) is _SP84:
        payload = _SP84.unpacker.pack(
            msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw,
            msg.yaw_rate, msg.type_mask, msg.target_system, msg.target_component, msg.coordinate_frame)
        return pack_frame(84, payload, seq, sysid, compid)
    if type(msg) is _SP82:
        payload = payload_82(msg.time_boot_ms, msg.target_system, msg.target_component, msg.type_mask, msg.q,
                             msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust)
        return pack_frame(82, payload, seq, sysid, compid)
    return None


def rx_record_class(cls) -> type:
    """A light stand-in for `cls` (a pymavlink message class) on the receive fast path: a tuple
    subclass of the frame's unpacked wire fields + (seq, sysid, compid), read by the same names
    (scalars: the wire value; arrays: a list, as pymavlink's decode gives) and the message
    methods the SITL and its tests use (get_type, get_msgId, get_srcSystem, get_srcComponent,
    get_seq, to_dict). Built per frame with one tuple construction, where a pymavlink
    object costs a constructor and a header object (~3 us). Read-only."""
    if any(f.startswith("char") for f in cls.fieldtypes):
        raise ValueError(f"{cls.msgname}: char fields are not supported by the receive fast path")
    lengths = cls.lengths
    n_flat = sum(lengths)
    attrs: dict = {"__slots__": (), "id": cls.id, "msgname": cls.msgname, "fieldnames": cls.fieldnames}
    for name, o in zip(cls.fieldnames, cls.orders):
        tip, L = sum(lengths[:o]), lengths[o]
        if L == 1:
            attrs[name] = property(operator.itemgetter(tip))
        else:
            attrs[name] = property(lambda t, a=tip, b=tip + L: list(t[a:b]))
    names, msg_id, msgname = tuple(cls.fieldnames), cls.id, cls.msgname
    attrs.update(
        get_type=lambda t: msgname,
        get_msgId=lambda t: msg_id,
        get_seq=lambda t: t[n_flat], get_srcSystem=lambda t: t[n_flat + 1], get_srcComponent=lambda t: t[n_flat + 2],
        to_dict=lambda t: {"mavpackettype": msgname, **{k: getattr(t, k) for k in names}},
        __repr__=lambda t: f"{msgname} {dict((k, getattr(t, k)) for k in names)}",
    )
    return type(cls.msgname.lower() + "_record", (tuple,), attrs)


def split_frames(data: bytes, wanted, fast_rx: dict = FAST_RX, starts: list | None = None) -> tuple[list, bytes, int]:
    """Walk the frames of one datagram (MAVLink 2: 10-byte header, payload, CRC 2, signature 13
    if incompat bit 0; MAVLink 1: 6-byte header).

    -> (fast, rest, bad): fast = [(msg_id, sysid, compid, fields tuple)] of the unsigned MAVLink 2
    frames of `fast_rx` with a valid CRC, in order; rest = the other frames whose id is in
    `wanted`, concatenated, for pymavlink (signed frames, MAVLink 1, anything unparseable: the
    rest of the datagram from there is kept, so the dialect's parser counts it as BAD_DATA);
    bad = `fast_rx` frames dropped for a wrong CRC. Frames of other ids are skipped unparsed.
    fast_rx={} only filters (a signed link: pymavlink checks every signature); wanted=ALL_IDS
    keeps every other frame in `rest`. `starts`: if given, the offset of each `fast` frame is
    appended to it.
    """
    fast, rest, bad = [], [], 0
    k, n = 0, len(data)
    while k < n:
        magic = data[k]
        if magic == 0xFD and k + 10 <= n:
            plen, incompat = data[k + 1], data[k + 2]
            size = 12 + plen + (13 if incompat & 1 else 0)
            msg_id = data[k + 7] | (data[k + 8] << 8) | (data[k + 9] << 16)
            spec = fast_rx.get(msg_id) if not incompat else None
            if spec is not None and k + size <= n:
                unpacker, extra = spec
                end = k + 10 + plen
                if crc16(data[k + 1:end] + extra) == (data[end] | (data[end + 1] << 8)):
                    full = unpacker.size
                    if plen >= full:  # (longer: extension fields this dialect's struct does not read)
                        fields = unpacker.unpack_from(data, k + 10)
                    else:  # MAVLink 2 truncated the trailing zeros
                        fields = unpacker.unpack(data[k + 10:end] + bytes(full - plen))
                    fast.append((msg_id, data[k + 5], data[k + 6], fields))
                    if starts is not None:
                        starts.append(k)
                else:
                    bad += 1
                k += size
                continue
        elif magic == 0xFE and k + 6 <= n:
            size = 8 + data[k + 1]
            msg_id = data[k + 5]
        else:
            rest.append(data[k:])
            break
        if msg_id in wanted:
            rest.append(data[k:k + size])
        k += size
    return fast, b"".join(rest) if rest else b"", bad
