"""Give a streamed .rrd its footer once the recording is complete.

rerun's FileSink keeps per-chunk metadata in memory for the file's footer (the chunk manifest)
for as long as the sink lives: with a flush every fraction of a second that is tens of MB per
minute of recording. The recorder therefore streams with `write_footer=False` (its memory
stays flat however long it records) and, after a clean stop, `finalize_rrd` rewrites the file
with `rerun rrd optimize` (which compacts the chunks and writes the footer) into a temporary
file beside it, renamed over the original only when that succeeded. A file that could not be
finalized (no rerun CLI, a kill during the rewrite) is kept as written: it is a valid RRD
stream that `review` and the viewer read, only `rerun rrd verify` reports the missing footer.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

__all__ = ["finalize_rrd", "rerun_cli"]


def rerun_cli() -> str | None:
    """The `rerun` executable next to this interpreter (the venv's), else on PATH, else None."""
    here = Path(sys.executable).parent / "rerun"
    if here.is_file() and os.access(here, os.X_OK):
        return str(here)
    return shutil.which("rerun")


def finalize_rrd(path: str | os.PathLike, timeout_s: float = 300.0) -> str | None:
    """Rewrite `path` with its footer (see the module docstring). None on success, else one
    line saying why the footer-less file was kept."""
    src = Path(path)
    cli = rerun_cli()
    if cli is None:
        return "no rerun CLI found: the .rrd has no footer (rerun rrd optimize adds it)"
    tmp = src.with_name(f".{src.name}.finalize-{os.getpid()}.rrd")
    try:
        p = subprocess.run([cli, "rrd", "optimize", str(src), "-o", str(tmp)], stdin=subprocess.DEVNULL,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=timeout_s)
        if p.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
            tail = " ".join(p.stderr.decode(errors="replace").split())[-200:]
            return f"rerun rrd optimize failed ({p.returncode}): {tail}"
        os.replace(tmp, src)
        return None
    except subprocess.TimeoutExpired:
        return f"rerun rrd optimize took longer than {timeout_s:g} s: the .rrd has no footer"
    except OSError as e:
        return f"finalizing {src}: {e.strerror or e}"
    finally:
        try:
            tmp.unlink()
        except OSError:
            pass
