"""A user's install from the wheel, end to end, timed per step (pass/fail, with the figures).

1. ``pip wheel`` of this checkout; 2. a fresh venv outside the repository and ``pip install`` of
the wheel (pip resolves the dependencies, from its cache when warm); 3. ``amrd warmup`` there,
cold (every kernel group compiles into the installed package's ``__pycache__``); 4. ``amrd sim
--goal 1.0 0.5`` from another directory: the goal reached, no "compiling" line (the cache is
warm), nothing written to the working directory.

The suite's ``tests/test_core_wheel_install.py`` checks what only the wheel can get wrong (its
files, entry points, shipped data, a cold compile of one group into the installed location);
this bench adds the minutes of compiling every group and the drive.

Run: ``python -m bench install`` or ``python bench/bench_install.py``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
import venv
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


class StepFailed(RuntimeError):
    pass


def step(name: str, argv: list[str], *, cwd: Path, timeout: float, env: dict[str, str] | None = None,
         times: dict[str, float]) -> subprocess.CompletedProcess[str]:
    t0 = time.monotonic()
    r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)
    times[name] = time.monotonic() - t0
    print(f"{name:<28} {times[name]:7.1f} s  (exit {r.returncode})", flush=True)
    if r.returncode != 0:
        raise StepFailed(f"{name}: exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return r


def main(argv: list[str] | None = None) -> int:
    from amrd.bus import free_tcp_port

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goal", nargs=2, type=float, default=(1.0, 0.5), metavar=("X", "Y"))
    ap.add_argument("--sim-timeout", type=float, default=120.0, help="amrd sim --timeout (sim seconds)")
    args = ap.parse_args(argv)
    times: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="amrd-install-") as tmp:
        root = Path(tmp)
        dist = root / "dist"
        try:
            step("pip wheel", [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(REPO)],
                 cwd=root, timeout=600, times=times)
            (wheel,) = dist.glob("amrd-*.whl")
            t0 = time.monotonic()
            venv.EnvBuilder(with_pip=True).create(root / "venv")
            times["venv"] = time.monotonic() - t0
            print(f"{'venv':<28} {times['venv']:7.1f} s", flush=True)
            bin_dir = root / "venv" / "bin"
            # without PYTHONPATH (the bench runner's points at this checkout, whose amrd.egg-info
            # pip would take for amrd already installed)
            env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "PYTHONPATH", "NUMBA_CACHE_DIR")}
            step("pip install (dependencies)", [str(bin_dir / "python"), "-m", "pip", "install", "-q", str(wheel)],
                 cwd=root, timeout=900, env=env, times=times)
            elsewhere = root / "elsewhere"
            elsewhere.mkdir()
            r = step("amrd warmup (cold)", [str(bin_dir / "amrd"), "warmup"], cwd=elsewhere, timeout=1800, env=env, times=times)
            compiled = [int(n) for n in re.findall(r"\((\d+) compiled", r.stdout)]
            if len(compiled) < 6 or sum(compiled) == 0:
                raise StepFailed(f"amrd warmup did not compile cold:\n{r.stdout}")
            goal = [f"{v:g}" for v in args.goal]
            r = step("amrd sim --goal", [str(bin_dir / "amrd"), "sim", "--goal", *goal, "--listen",
                                         f"tcp/127.0.0.1:{free_tcp_port()}", "--timeout", str(args.sim_timeout)],
                     cwd=elsewhere, timeout=args.sim_timeout * 3 + 120, env=env, times=times)
            if f"Reached the goal ({goal[0]}, {goal[1]})" not in r.stdout:
                raise StepFailed(f"amrd sim did not reach the goal:\n{r.stdout[-2000:]}")
            if "compiling" in r.stderr:
                raise StepFailed(f"amrd sim compiled after amrd warmup:\n{r.stderr[-2000:]}")
            left = [p.name for p in elsewhere.iterdir() if p.name != "maps"]
            if left:
                raise StepFailed(f"amrd sim wrote into the working directory: {left}")
        except (StepFailed, subprocess.TimeoutExpired) as exc:
            print(f"FAILED: {exc}", file=sys.stderr)
            return 1
    print(f"install to goal: {sum(times.values()):.1f} s in all; cold warm-up {times['amrd warmup (cold)']:.1f} s "
          f"({100 * times['amrd warmup (cold)'] / sum(times.values()):.0f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
