"""MAVLink 2 framing without pymavlink's objects, for the frames the control loop handles every tick.

Per tick an agent sends SET_POSITION_TARGET_LOCAL_NED (#84) and, in rigid-body mode,
SET_ATTITUDE_TARGET (#82), and reads ATTITUDE_QUATERNION (#31) and LOCAL_POSITION_NED (#32) at
50 Hz. pymavlink builds a message object, a header object and a CRC object for each frame and
walks a parser state machine for each one it reads; that is about a fifth of an agent's CPU when
20+ processes share two cores. Here a frame is one struct pack or unpack and one CRC call.

Frame (MAVLink 2, unsigned): magic 0xFD, len, incompat_flags, compat_flags, seq, sysid, compid,
msgid (3 bytes LE), payload (trailing zero bytes stripped), CRC-16/MCRF4XX over bytes 1.. of the
header and the payload, then the message's crc_extra byte. Sent frames are byte for byte what
pymavlink's `pack()` gives (tests/test_mavlink_fast.py checks it). Signed links keep pymavlink, which signs
and checks signatures (with `mavlink_signing.check_signature`: verified before the stream
timestamp advances); so do MAVLink 1 frames and every other message.
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mavlink

try:  # pymavlink's own fast CRC (a dependency of pymavlink)
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover - the slow path still works
    def _crc16(data: bytes, crc: int = 0xFFFF) -> int:
        for b in data:
            tmp = b ^ (crc & 0xFF)
            tmp = (tmp ^ (tmp << 4)) & 0xFF
            crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
        return crc & 0xFFFF

__all__ = ["FAST_RX", "pack_frame", "frame_of", "split_frames"]

_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (lo 16, hi 8)
_CRC = struct.Struct("<H")
_SP84 = mavlink.MAVLink_set_position_target_local_ned_message
_SP82 = mavlink.MAVLink_set_attitude_target_message
_CRC_EXTRA_BYTE = {m.id: bytes((m.crc_extra,)) for m in (_SP84, _SP82, mavlink.MAVLink_attitude_quaternion_message,
                                                           mavlink.MAVLink_local_position_ned_message)}

# messages read here: msg id -> (payload struct, crc_extra byte)
FAST_RX = {m.id: (m.unpacker, _CRC_EXTRA_BYTE[m.id]) for m in (mavlink.MAVLink_attitude_quaternion_message,
                                                                mavlink.MAVLink_local_position_ned_message)}


def pack_frame(msg_id: int, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """One unsigned MAVLink 2 frame of `payload` (full length; trailing zeros are stripped)."""
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:
        n -= 1
    head = _HEADER.pack(0xFD, n, 0, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    body = payload[:n]
    crc = _crc16(_CRC_EXTRA_BYTE[msg_id], _crc16(body, _crc16(head[1:], 0xFFFF)))
    return b"".join((head, body, _CRC.pack(crc)))


def frame_of(msg, seq: int, sysid: int, compid: int) -> bytes | None:
    """The frame of a #84 or #82 message object (as setpoints.py builds them), else None."""
    if type(msg) is _SP84:
        payload = _SP84.unpacker.pack(
            msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw,
            msg.yaw_rate, msg.type_mask, msg.target_system, msg.target_component, msg.coordinate_frame)
        return pack_frame(84, payload, seq, sysid, compid)
    if type(msg) is _SP82:
        q = msg.q
        payload = _SP82.unpacker.pack(msg.time_boot_ms, q[0], q[1], q[2], q[3], msg.body_roll_rate, msg.body_pitch_rate,
                                      msg.body_yaw_rate, msg.thrust, msg.target_system, msg.target_component, msg.type_mask)
        return pack_frame(82, payload, seq, sysid, compid)
    return None


def split_frames(data: bytes, wanted: frozenset, fast_rx: dict = FAST_RX) -> tuple[list, bytes, int]:
    """Walk the frames of one datagram (MAVLink 2: 10-byte header, payload, CRC 2, signature 13
    if incompat bit 0; MAVLink 1: 6-byte header).

    -> (fast, rest, bad): fast = [(msg_id, sysid, compid, fields tuple)] of the unsigned MAVLink 2
    frames of `fast_rx` with a valid CRC, in order; rest = the other frames whose id is in
    `wanted`, concatenated, for pymavlink (signed frames, MAVLink 1, anything unparseable: the
    rest of the datagram from there is kept, so the dialect's parser counts it as BAD_DATA);
    bad = `fast_rx` frames dropped for a wrong CRC. Frames of other ids are skipped unparsed.
    fast_rx={} only filters (a signed link: pymavlink checks every signature).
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
                if _crc16(extra, _crc16(data[k + 1:end], 0xFFFF)) == (data[end] | (data[end + 1] << 8)):
                    payload = data[k + 10:end]
                    if plen < unpacker.size:  # MAVLink 2 truncated the trailing zeros
                        payload = payload + bytes(unpacker.size - plen)
                    elif plen > unpacker.size:
                        payload = payload[:unpacker.size]
                    fast.append((msg_id, data[k + 5], data[k + 6], unpacker.unpack(payload)))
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
    return fast, b"".join(rest), bad
