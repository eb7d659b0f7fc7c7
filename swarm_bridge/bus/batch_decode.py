"""Decoding many bus payloads at once: `schema.decode`'s checks, vectorized over a batch.

`decode_batch(payloads, n)` -> one entry per payload: the message `schema.decode(p, n)` returns
for it, or the `SchemaError` it raises. Camera, Range, Share and State payloads are checked with
numpy over the whole batch (header, lengths, finiteness, unit norms, signs, flags, ids); a payload
these checks do not pass, and every payload of another type, goes through `schema.decode` itself,
so what is rejected, and the error's text and reason, are the decoder's own. The batch checks are
the decoder's checks with the same floating-point expressions (|b|^2 = x*x + y*y + z*z, |q| =
sqrt of the four squares summed left to right), so a payload passes here exactly when the decoder
accepts it (tests/test_batch_decode.py compares both on random valid and corrupted payloads).

For processes that read every message of a run (the recorder): the batch checks cost a fixed
number of numpy calls per type, so fewer than `MIN_BATCH` payloads of a type are decoded one by
one (tests/bench/bench_decode_batch.py measures both).
"""

from __future__ import annotations

import numpy as np

from .codes import EDGE_DISTANCE, MAGIC, MODE_MULTIROTOR, SCHEMA_VERSION, UNIT_TOL, MsgType, SchemaError, _STATE_FLAGS_ALL
from .measurements import Camera, Range
from .schema import Message, decode
from .vehicle_messages import Share, State

__all__ = ["decode_batch", "MIN_BATCH"]

MIN_BATCH = 32  # payloads of one type; fewer: schema.decode per payload costs less

_TOL2 = 2.0 * UNIT_TOL  # |b|^2 - 1 ~ 2 (|b| - 1): wire._check_unit_flat
_HDR = [("magic", "S2"), ("version", "u1"), ("type", "u1"), ("body_len", "<u4")]
_HDR_DT = np.dtype(_HDR)
_MEAS_DT = np.dtype(_HDR + [("agent", "<u2"), ("k", "<u2"), ("seq", "<u8"), ("t_sim", "<f8"), ("t_wall", "<f8")])
_SHARE_DT = np.dtype(_HDR + [("agent", "<u2"), ("k", "<u2"), ("seq", "<u8"), ("t_sim", "<f8"), ("t_meas", "<f8"),
                             ("q", "<f8", (4,))])
_STATE_DT = np.dtype(_HDR + [("agent", "<u2"), ("cmode", "u1"), ("L", "u1"), ("flags", "<u4"), ("seq", "<u8"),
                             ("sent", "<u8"), ("rejected", "<u8"), ("stale", "<u8"), ("dropped", "<u8"),
                             ("f", "<f8", (26,))])
_MEAS_HEAD = ("agent", "seq", "t_sim", "t_wall")  # Camera's and Range's first four fields
_MEAS_BODY, _SHARE_BODY, _STATE_BODY = (_MEAS_DT.itemsize - 8, _SHARE_DT.itemsize - 8, _STATE_DT.itemsize - 8)


def _rows(u8: np.ndarray, pos: np.ndarray, dt: np.dtype) -> np.ndarray:
    """The `dt.itemsize` bytes at each offset of `pos` (M,) as (M,) records of `dt` (a copy)."""
    return u8[pos[:, None] + np.arange(dt.itemsize)].view(dt).reshape(len(pos))


def _col(u8: np.ndarray, pos: np.ndarray, dtype: str, width: int = 1) -> np.ndarray:
    """`width` values of `dtype` at each byte offset of `pos` (K,): (K,) or (K, width)."""
    size = np.dtype(dtype).itemsize * width
    a = u8[pos[:, None] + np.arange(size)].view(dtype)
    return a.reshape(len(pos)) if width == 1 else a


def _entries(k: np.ndarray):
    """Per entry of messages with k (M,) entries each: (its message (K,), its index e in it (K,),
    first entry of each message (M + 1,))."""
    start = np.zeros(len(k) + 1, np.int64)
    np.cumsum(k, out=start[1:])
    msg = np.repeat(np.arange(len(k)), k)
    return msg, np.arange(int(start[-1])) - start[msg], start


def _unit_q(q: np.ndarray) -> np.ndarray:
    """(M, 4) -> (M,) bool: finite and |q| within UNIT_TOL of 1 (wire._unit_q)."""
    with np.errstate(all="ignore"):  # NaN / huge values: rejected by the comparisons
        nrm = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])
        return np.isfinite(q).all(axis=1) & (np.abs(nrm - 1.0) <= UNIT_TOL)


def _unit_rows(b: np.ndarray) -> np.ndarray:
    """(K, 3) finite rows -> (K,) bool: |b|^2 within 2 UNIT_TOL of 1 (wire._check_unit_flat)."""
    with np.errstate(over="ignore"):  # |b|^2 = inf: rejected by the comparison
        d = b[:, 0] * b[:, 0] + b[:, 1] * b[:, 1] + b[:, 2] * b[:, 2] - 1.0
    return (-_TOL2 <= d) & (d <= _TOL2)


def _ids_ok(ids: np.ndarray, msg: np.ndarray, agent: np.ndarray, n: int | None, M: int) -> np.ndarray:
    """(M,) bool: each message's ids < n, without duplicates, none its own agent (wire._check_id_list)."""
    bad = ids == agent[msg]
    if n is not None:
        bad |= ids >= n
    key = np.sort(msg * 65536 + ids)
    dup = np.flatnonzero(key[1:] == key[:-1])
    out = np.bincount(msg[bad], minlength=M) == 0
    out[key[dup + 1] // 65536] = False
    return out


def _per_msg(ok_entry: np.ndarray, msg: np.ndarray, M: int) -> np.ndarray:
    """(K,) entry checks -> (M,) bool: every entry of the message passed."""
    return np.bincount(msg[~ok_entry], minlength=M) == 0


def _emit(out: list, where: list, r: np.ndarray, heads: tuple, sel: np.ndarray, ok: np.ndarray, start: np.ndarray,
          make) -> None:
    """out[where[m]] = make(m, lo, hi, head) for each message m of `sel` that passed `ok`: head = its
    fields `heads` of `r` as Python scalars, its entries lo:hi of the batch's entry arrays."""
    rows = list(zip(*(r[f][sel].tolist() for f in heads)))
    okl, st = ok[sel].tolist(), start.tolist()
    for j, m in enumerate(sel.tolist()):
        if okl[j]:
            out[where[m]] = make(m, st[j], st[j + 1], rows[j])


def _agent_ok(agent: np.ndarray, n: int | None) -> np.ndarray:
    return np.ones(len(agent), bool) if n is None else agent < n


def _camera(u8, pos, body_len, n, out, where) -> None:
    r = _rows(u8, pos, _MEAS_DT)
    k = r["k"].astype(np.int64)
    end = _MEAS_BODY + 34 * k
    has_q = body_len == end + 32
    M = len(pos)
    ok = (has_q | (body_len == end)) & _agent_ok(r["agent"], n) & np.isfinite(r["t_sim"]) & np.isfinite(r["t_wall"])
    q = np.full((M, 4), np.nan)
    iq = np.flatnonzero(has_q)
    if len(iq):
        q[iq] = _col(u8, pos[iq] + 8 + end[iq], "<f8", 4)
        ok[iq] &= _unit_q(q[iq])
    # entries of the messages whose lengths hold them
    sel = np.flatnonzero(ok)
    msg, e, start = _entries(k[sel])
    base = pos[sel][msg] + 8 + _MEAS_BODY
    ke = k[sel][msg]
    b = _col(u8, base + 24 * e, "<f8", 3)
    std = _col(u8, base + 24 * ke + 8 * e, "<f8")
    ids = _col(u8, base + 32 * ke + 2 * e, "<u2").astype(np.int64)
    Ms = len(sel)
    fin = np.isfinite(b).all(axis=1) & np.isfinite(std)
    ok_e = fin & (std >= 0.0)
    ok_e[fin] &= _unit_rows(b[fin])
    ok[sel] = _per_msg(ok_e, msg, Ms) & _ids_ok(ids, msg, r["agent"][sel].astype(np.int64), n, Ms)
    hq = has_q.tolist()
    _emit(out, where, r, _MEAS_HEAD, sel, ok, start, lambda m, lo, hi, h: Camera(
        *h, ids[lo:hi], b[lo:hi], std[lo:hi], q[m] if hq[m] else None))


def _range(u8, pos, body_len, n, out, where) -> None:
    r = _rows(u8, pos, _MEAS_DT)
    k = r["k"].astype(np.int64)
    ok = (body_len == _MEAS_BODY + 18 * k) & _agent_ok(r["agent"], n) & np.isfinite(r["t_sim"]) & np.isfinite(r["t_wall"])
    sel = np.flatnonzero(ok)
    msg, e, start = _entries(k[sel])
    base = pos[sel][msg] + 8 + _MEAS_BODY
    ke = k[sel][msg]
    rng = _col(u8, base + 8 * e, "<f8")
    std = _col(u8, base + 8 * ke + 8 * e, "<f8")
    ids = _col(u8, base + 16 * ke + 2 * e, "<u2").astype(np.int64)
    Ms = len(sel)
    ok_e = np.isfinite(rng) & np.isfinite(std) & (rng > 0.0) & (std >= 0.0)
    ok[sel] = _per_msg(ok_e, msg, Ms) & _ids_ok(ids, msg, r["agent"][sel].astype(np.int64), n, Ms)
    _emit(out, where, r, _MEAS_HEAD, sel, ok, start, lambda m, lo, hi, h: Range(
        *h, ids[lo:hi], rng[lo:hi], std[lo:hi]))


def _share(u8, pos, body_len, n, out, where) -> None:
    r = _rows(u8, pos, _SHARE_DT)
    k = r["k"].astype(np.int64)
    q = r["q"]
    ok = ((body_len == _SHARE_BODY + 68 * k) & _agent_ok(r["agent"], n) & np.isfinite(r["t_sim"])
          & np.isfinite(r["t_meas"]) & _unit_q(q))
    sel = np.flatnonzero(ok)
    msg, e, start = _entries(k[sel])
    base = pos[sel][msg] + 8 + _SHARE_BODY
    ke = k[sel][msg]
    b = _col(u8, base + 24 * e, "<f8", 3)
    bstar = _col(u8, base + 24 * ke + 24 * e, "<f8", 3)
    rng = _col(u8, base + 48 * ke + 8 * e, "<f8")
    dstar = _col(u8, base + 56 * ke + 8 * e, "<f8")
    ids = _col(u8, base + 64 * ke + 2 * e, "<u2").astype(np.int64)
    flags = _col(u8, base + 66 * ke + 2 * e, "<u2").astype(np.int64)
    Ms = len(sel)
    fin = np.isfinite(b).all(axis=1) & np.isfinite(bstar).all(axis=1)
    ok_e = fin.copy()
    ok_e[fin] &= _unit_rows(b[fin]) & _unit_rows(bstar[fin])
    with np.errstate(invalid="ignore"):  # r, dstar: NaN (not measured / not a distance edge), else finite > 0
        ok_e &= ~((rng <= 0.0) | (rng == np.inf) | (dstar <= 0.0) | (dstar == np.inf))
    ok_e &= (flags > 0) & (flags <= 3) & ~(((flags & EDGE_DISTANCE) != 0) & np.isnan(dstar))
    ok[sel] = _per_msg(ok_e, msg, Ms) & _ids_ok(ids, msg, r["agent"][sel].astype(np.int64), n, Ms)
    _emit(out, where, r, ("agent", "seq", "t_sim", "t_meas"), sel, ok, start, lambda m, lo, hi, h: Share(
        *h, q[m], ids[lo:hi], flags[lo:hi], b[lo:hi], rng[lo:hi], bstar[lo:hi], dstar[lo:hi]))


def _state(u8, pos, body_len, n, out, where) -> None:
    r = _rows(u8, pos, _STATE_DT)
    f = r["f"]
    q = f[:, 6:10]
    ok = ((body_len == _STATE_BODY + r["L"].astype(np.int64)) & _agent_ok(r["agent"], n)
          & (r["cmode"] <= MODE_MULTIROTOR) & ((r["flags"] & ~np.uint32(_STATE_FLAGS_ALL)) == 0)
          & np.isfinite(f[:, 0]) & np.isfinite(f[:, 1]) & ~np.isinf(f).any(axis=1)
          & (np.isnan(q).all(axis=1) | _unit_q(q)))
    sel = np.flatnonzero(ok).tolist()
    cols = {name: r[name].tolist() for name in ("agent", "seq", "sent", "rejected", "stale", "dropped", "flags",
                                                 "cmode", "L")}
    fl = f.tolist()
    for m in sel:
        p = int(pos[m]) + 8 + _STATE_BODY
        try:
            text = bytes(u8[p:p + cols["L"][m]]).decode("utf-8")
        except UnicodeDecodeError:
            continue  # schema.decode gives the error
        a, s = f[m], fl[m]
        out[where[m]] = State(
            agent=cols["agent"][m], seq=cols["seq"][m], t_sim=s[0], t_wall=s[1], t_meas=s[2], p_ned=a[3:6],
            q_ned_body=a[6:10], v_body_cmd=a[10:13], w_body_cmd=a[13:16], sp_v_ned=a[16:19], sp_yaw_rate=s[19],
            sp_body_rates=a[20:23], max_bearing_error=s[23], loop_latency=s[24], loop_period=s[25],
            setpoints_sent=cols["sent"][m], rejected=cols["rejected"][m], stale=cols["stale"][m],
            dropped=cols["dropped"][m], flags=cols["flags"][m], control_mode=cols["cmode"][m], flight_mode=text)


_FAST = {int(MsgType.CAMERA): (_camera, _MEAS_BODY), int(MsgType.RANGE): (_range, _MEAS_BODY),
         int(MsgType.SHARE): (_share, _SHARE_BODY), int(MsgType.STATE): (_state, _STATE_BODY)}


def decode_batch(payloads: list[bytes], n: int | None = None) -> list[Message | SchemaError]:
    """Per payload (bytes) the message schema.decode(payload, n) returns, or the SchemaError it raises."""
    M = len(payloads)
    out: list = [None] * M
    if M >= MIN_BATCH:
        lens = np.fromiter(map(len, payloads), np.int64, M)
        u8 = np.frombuffer(b"".join(payloads), np.uint8)
        pos = np.zeros(M, np.int64)
        np.cumsum(lens[:-1], out=pos[1:])
        idx = np.flatnonzero(lens >= 8)
        h = _rows(u8, pos[idx], _HDR_DT)
        body_len = h["body_len"].astype(np.int64)
        good = (h["magic"] == MAGIC) & (h["version"] == SCHEMA_VERSION) & (body_len + 8 == lens[idx])
        for t, (fn, fixed) in _FAST.items():
            sel = np.flatnonzero(good & (h["type"] == t) & (body_len >= fixed))
            if len(sel) >= MIN_BATCH:
                fn(u8, pos[idx[sel]], body_len[sel], n, out, idx[sel].tolist())
    for m in range(M):
        if out[m] is None:
            try:
                out[m] = decode(payloads[m], n)
            except SchemaError as e:
                out[m] = e
    return out
