"""Run a bench of an older commit beside this tree's, in one locked run (``bench_codec_history``,
``bench_scan_to_wheels``).

``checkout(rev)`` extracts ``amrd/`` and ``bench/`` of ``rev`` from this repository's git
history (``git archive``) into a temporary folder; ``run_tree(tree, ...)`` runs a command there
with that tree first on ``PYTHONPATH``, so ``import amrd`` is that commit's code (the installed
dependencies are this checkout's: the commits compared must share them).
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import tarfile
import tempfile
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: The last commit with the generated codec (four encode and three decode paths, source compiled
#: per class) and the bus's hand-written waiter: the parent of the commit that replaced them with
#: one encoder and one decoder (``git log -- amrd/messages/base.py``).
BEFORE_ONE_CODEC = "b8f8362"

#: The last commit whose plain A* and JPS each wrote the open-list push out (the planner's search
#: kernels before they shared ``_push_open``; ``bench_planner_history``).
BEFORE_SHARED_PUSH = "4b69854"


@contextlib.contextmanager
def checkout(rev: str, extra: tuple[str, ...] = ()) -> Iterator[Path]:
    """``amrd/`` and ``bench/`` of ``rev`` (and the folders ``extra`` names, e.g. ``etc``) in a
    temporary folder (removed afterwards)."""
    data = subprocess.run(["git", "archive", "--format=tar", rev, "amrd", "bench", *extra], cwd=REPO,
                          capture_output=True, check=True).stdout
    with tempfile.TemporaryDirectory(prefix=f"amrd-{rev}-") as tmp:
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            tar.extractall(tmp, filter="data")
        yield Path(tmp)


def run_tree(tree: Path, args: list[str], timeout: float = 600.0) -> str:
    """stdout of ``python ARGS`` run in ``tree`` with ``tree`` first on the import path; a
    failure raises with the command's stderr."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    env.pop("NUMBA_CACHE_DIR", None)
    p = subprocess.run([sys.executable, *args], cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} in {tree.name} exited {p.returncode}:\n{p.stderr[-3000:]}")
    return p.stdout


def rev_label(rev: str) -> str:
    return subprocess.run(["git", "log", "-1", "--format=%h %ad", "--date=format:%H:%M", rev], cwd=REPO,
                          capture_output=True, text=True, check=True).stdout.strip()
