"""Discover and run every ``bench/bench_*.py``: ``python -m bench [FILTER ...]``.

A FILTER selects the benches whose name (``bus`` for bench_bus.py) contains it, or the one
bench it names exactly. Each bench runs
in its own subprocess, so a crash, a hang (``--timeout``) or a leaked zenoh session in one bench
cannot stop the others; the exit code is non-zero when any bench failed.

Timings are taken under one machine-wide lock (``flock`` on ``amrd-bench.lock`` in the system's
temporary folder, ``AMRD_BENCH_LOCK`` to override), held for each bench, so that benches started
in parallel (by other checkouts or sessions) run one at a time and do not distort each other.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def discover(filters: list[str]) -> list[str]:
    names = sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))
    if filters:
        # a filter that names a bench exactly selects that one only (``slam``, not ``slam_loop``)
        names = [n for n in names if any(f == n or (f in n and f not in names) for f in filters)]
    return names


def lock_path() -> str:
    return os.environ.get("AMRD_BENCH_LOCK") or os.path.join(tempfile.gettempdir(), "amrd-bench.lock")


@contextlib.contextmanager
def machine_lock():
    """Hold the machine-wide benchmark lock (waiting for it, and saying so when it is taken)."""
    with open(lock_path(), "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting for the benchmark lock {lock_path()} (another benchmark is running)", flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def run_one(name: str, timeout: float) -> tuple[int, float]:
    code = f"import sys; import bench.bench_{name} as m; r = m.main(); sys.exit(r if isinstance(r, int) else 0)"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    with machine_lock():
        return _run_locked(name, code, env, timeout)


def _run_locked(name: str, code: str, env: dict[str, str], timeout: float) -> tuple[int, float]:
    t0 = time.monotonic()
    try:
        # main() reads sys.argv: give it none of ours.
        rc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        print(f"bench {name}: timed out after {timeout:g} s", flush=True)
        rc = -1
    return rc, time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    ap.add_argument("filters", nargs="*", help="run only benches whose name contains one of these")
    ap.add_argument("--timeout", type=float, default=900.0, help="per-bench time limit (s)")
    ap.add_argument("--list", action="store_true", help="list the benches and exit")
    args = ap.parse_args(argv)
    names = discover(args.filters)
    if args.list:
        print("\n".join(names))
        return 0
    if not names:
        print(f"no bench matches {args.filters}; available: {', '.join(discover([]))}", file=sys.stderr)
        return 2
    results = []
    for name in names:
        print(f"\n===== bench {name} =====", flush=True)
        rc, took = run_one(name, args.timeout)
        results.append((name, rc, took))
    print("\n===== summary =====")
    for name, rc, took in results:
        print(f"{name:<16} {'ok' if rc == 0 else f'FAILED (exit {rc})':<18} {took:7.1f} s")
    return 0 if all(rc == 0 for _, rc, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
