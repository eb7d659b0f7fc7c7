"""Reading a swarm-bridge .rrd back: `load(path)` collects every chunk with rerun's own reader
(`rerun.chunk.RrdReader(path).stream().collect()`, which also reads a file without a footer)
into a `Recording`, whose accessors return the layout's entities as numpy arrays.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np

from swarm_bridge.errors import UserError

from . import layout as L


@dataclass
class Recording:
    """What review needs from a .rrd, as arrays. Times are sim seconds."""

    path: str
    entities: dict[str, list] = field(default_factory=dict)  # entity path -> [pyarrow RecordBatch]
    recording_ids: list[str] = field(default_factory=list)  # every recording in the file
    recording_id: str | None = None  # the one read

    def has(self, path: str) -> bool:
        return ("/" + path.strip("/")) in self.entities

    def batches(self, path: str) -> list:
        return self.entities.get("/" + path.strip("/"), [])

    def paths(self, prefix: str) -> list[str]:
        pre = "/" + prefix.strip("/")
        return sorted(p for p in self.entities if p == pre or p.startswith(pre + "/"))

    # ---------------------------------------------------------------- column access

    def column(self, path: str, name: str, static: bool | None = None) -> list:
        """Per-row values of component `name` (lists), over all chunks of `path`, in file order."""
        out: list = []
        for rb in self.batches(path):
            if name in rb.schema.names:
                out.extend(rb.column(name).to_pylist())
        return out

    def text(self, path: str) -> str | None:
        """The last TextDocument text at `path`."""
        vals = [v for v in self.column(path, "TextDocument:text") if v]
        return vals[-1][0] if vals else None

    def record(self, path: str) -> dict[str, np.ndarray]:
        """AnyValues rows at `path`: field -> (rows,) array (one value per row), file order.

        Also `_sim_time` (s, from the index). A field missing from some chunk is NaN / None there.
        """
        parts: list[tuple[int, dict[str, np.ndarray]]] = []
        for rb in self.batches(path):
            cols = {}
            for name in rb.schema.names:
                if name.startswith("rerun.") or name in (L.WALL_TIME, "log_time", "log_tick"):
                    continue
                cols["_sim_time" if name == L.SIM_TIME else name] = _one_per_row(rb.column(name))
            parts.append((rb.num_rows, cols))
        names: list[str] = []
        for _, cols in parts:
            names += [n for n in cols if n not in names]
        out: dict[str, np.ndarray] = {}
        for n in names:
            pieces = []
            for k, cols in parts:
                if n in cols:
                    pieces.append(cols[n])
                else:
                    pieces.append(np.full(k, np.nan) if not any(c[n].dtype == object for _, c in parts if n in c)
                                  else np.full(k, None, dtype=object))
            kinds = {p.dtype.kind for p in pieces}
            out[n] = np.concatenate(pieces) if len(kinds) == 1 else np.concatenate([p.astype(object) for p in pieces])
        return out

    def poses(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Agent i's logged poses: t (T,) s, p (T, 3) NED m, q (T, 4) x, y, z, w; sorted by t."""
        import pyarrow as pa
        import pyarrow.compute as pc

        ts, ps, qs = [], [], []
        for rb in self.batches(L.agent_path(i)):
            names = rb.schema.names
            if L.SIM_TIME not in names or "Transform3D:translation" not in names:
                continue
            t = rb.column(L.SIM_TIME).cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
            tr = rb.column("Transform3D:translation")
            keep = pc.list_value_length(tr).fill_null(0).to_numpy(zero_copy_only=False) == 1
            p = tr.filter(pa.array(keep)).flatten().flatten().to_numpy(zero_copy_only=False).reshape(-1, 3)
            if "Transform3D:quaternion" in names:
                qc = rb.column("Transform3D:quaternion").filter(pa.array(keep))
                qlen = pc.list_value_length(qc).fill_null(0).to_numpy(zero_copy_only=False)
                q = np.tile([0.0, 0.0, 0.0, 1.0], (len(qlen), 1))
                q[qlen == 1] = qc.filter(pa.array(qlen == 1)).flatten().flatten().to_numpy(
                    zero_copy_only=False).reshape(-1, 4)
            else:
                q = np.tile([0.0, 0.0, 0.0, 1.0], (len(p), 1))
            ts.append(t[keep])
            ps.append(p.astype(float))
            qs.append(q.astype(float))
        if not ts:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))
        t = np.concatenate(ts)
        order = np.argsort(t, kind="stable")
        return t[order], np.concatenate(ps)[order], np.concatenate(qs)[order]

    def pose_agents(self) -> list[int]:
        pre = "/" + L.agent_path(0).rsplit("/", 1)[0] + "/"
        out = []
        for p in self.entities:
            if p.startswith(pre):
                rest = p[len(pre):]
                if rest.isdigit() and any("Transform3D:translation" in rb.schema.names for rb in self.entities[p]):
                    out.append(int(rest))
        return sorted(out)

    def events(self) -> list[tuple[str, float, str, str]]:
        """Every TextLog row under /events: (entity, t_sim, level, text), sorted by t_sim."""
        import pyarrow as pa

        out = []
        for path in self.paths("events"):
            for rb in self.entities[path]:
                names = rb.schema.names
                if "TextLog:text" not in names:
                    continue
                t = (rb.column(L.SIM_TIME).cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
                     if L.SIM_TIME in names else np.full(rb.num_rows, np.nan))
                texts = rb.column("TextLog:text").to_pylist()
                levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in names else [None] * len(texts)
                for tk, tx, lv in zip(t, texts, levels):
                    if tx:
                        out.append((path, float(tk), (lv or ["INFO"])[0], tx[0]))
        out.sort(key=lambda e: e[1])
        return out


def _one_per_row(col) -> np.ndarray:
    """A chunk column (list<T> with one value per row, or a time index) -> (rows,) numpy array."""
    import pyarrow as pa

    t = col.type
    if pa.types.is_duration(t) or pa.types.is_timestamp(t):
        return col.cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        import pyarrow.compute as pc

        lengths = pc.list_value_length(col).fill_null(0).to_numpy(zero_copy_only=False)
        flat = col.flatten()
        if np.all(lengths == 1):
            if pa.types.is_string(flat.type) or pa.types.is_large_string(flat.type):
                return np.asarray(flat.to_pylist(), dtype=object)
            return flat.to_numpy(zero_copy_only=False)
        vals = col.to_pylist()
        return np.asarray([v[0] if v else None for v in vals], dtype=object)
    return np.asarray(col.to_pylist(), dtype=object)


def load(path: str | os.PathLike, recording_id: str | None = None) -> Recording:
    """Read every chunk of one recording in an .rrd (footer or not). UserError if unreadable.

    recording_id: which recording of a merged file (`rerun rrd merge`); default the first.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise UserError(f"{path}: file not found")
    if os.path.getsize(path) == 0:
        raise UserError(f"{path}: empty file, not an .rrd recording")
    import rerun as rr

    try:
        with warnings.catch_warnings():  # a killed writer's file has no footer: read it all the same
            warnings.simplefilter("ignore")
            reader = rr.chunk.RrdReader(path)
            entries = reader.recordings()
            ids = [e.recording_id for e in entries]
            if recording_id is not None and recording_id not in ids:
                raise UserError(f"{path}: no recording {recording_id!r} (recordings: {', '.join(ids) or 'none'})")
            entry = entries[ids.index(recording_id)] if recording_id is not None else None
            store = reader.stream(store=entry).collect()
    except UserError:
        raise
    except Exception as e:  # rerun raises ValueError/OSError/its own errors on garbage
        msg = " ".join(str(e).split()) or type(e).__name__
        raise UserError(f"{path}: not a readable .rrd recording ({msg[:200]})") from None
    recording = Recording(path=path, recording_ids=ids,
                          recording_id=recording_id if recording_id is not None else (ids[0] if ids else None))
    n_chunks = 0
    for ch in store.stream():
        recording.entities.setdefault(str(ch.entity_path), []).append(ch.to_record_batch())
        n_chunks += 1
    if n_chunks == 0:
        raise UserError(f"{path}: the recording holds no data")
    return recording
