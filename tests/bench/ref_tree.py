"""The code at a git ref as a source tree for side-by-side benchmarks (`--ab REF`).

    with ref_worktree("main~3") as old:   # a detached worktree, removed on exit
        run(..., env=dict(os.environ, PYTHONPATH=str(old)))

Child processes run the old code with PYTHONPATH (and cwd) at the returned path.
"""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[2]


@contextlib.contextmanager
def ref_worktree(ref: str, repo: Path = ROOT) -> Iterator[Path]:
    """A detached `git worktree` of `ref` in a fresh temporary directory; removed (with its
    administrative entry) when the block ends, also on error."""
    sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "--verify", f"{ref}^{{commit}}"],
                         capture_output=True, text=True, check=True).stdout.strip()
    path = Path(tempfile.mkdtemp(prefix=f"world-ref-{sha[:10]}-"))
    path.rmdir()  # git worktree add wants to create it
    subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(path), sha], check=True,
                   capture_output=True)
    try:
        yield path
    finally:
        subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(path)], capture_output=True)
        subprocess.run(["git", "-C", str(repo), "worktree", "prune"], capture_output=True)
