"""The wheel, installed in a fresh venv outside the repository, runs ``amrd sim --goal`` from
another directory: the shipped configs and maps are package data, and matplotlib is only an
extra. pip resolves the dependencies as a user's install would (from its local cache when
warm); the numba kernels compile cold in the new venv (``amrd warmup`` first, with its lines).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from conftest import REPO, free_tcp_port

pytestmark = pytest.mark.slow


def _run(argv, *, cwd, timeout, env=None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


@pytest.mark.timeout(900)
def test_wheel_in_a_fresh_venv_runs_the_sim_from_any_directory(tmp_path):
    dist = tmp_path / "dist"
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(REPO)], cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = dist.glob("amrd-*.whl")
    assert "BuildBackendWarning" not in r.stderr and "license" not in r.stderr.lower(), r.stderr

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    bin_dir = env_dir / "bin"
    r = _run([str(bin_dir / "python"), "-m", "pip", "install", "-q", str(wheel)], cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "PYTHONPATH", "NUMBA_CACHE_DIR")}

    # the package is the installed one, not this checkout
    r = _run([str(bin_dir / "python"), "-c", "import amrd, importlib.util; print(amrd.__file__); "
              "print(importlib.util.find_spec('matplotlib') is None)"], cwd=elsewhere, timeout=60, env=env)
    where, no_matplotlib = r.stdout.split()
    assert Path(where).is_relative_to(env_dir) and no_matplotlib == "True", r.stdout + r.stderr
    r = _run([str(bin_dir / "amrd"), "check-config", "etc/amrd.yaml"], cwd=elsewhere, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    r = _run([str(bin_dir / "amrd"), "experiment", "--runs", "1"], cwd=elsewhere, timeout=120, env=env)
    assert r.returncode == 2 and "pip install 'amrd[report]'" in r.stderr and "--no-plots" in r.stderr, r.stderr

    r = _run([str(bin_dir / "amrd"), "warmup"], cwd=elsewhere, timeout=600, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    compiled = [int(n) for n in re.findall(r"\((\d+) compiled", r.stdout)]
    assert len(compiled) >= 6 and sum(compiled) > 0, r.stdout  # cold: this venv had no cache

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = _run([str(bin_dir / "amrd"), "sim", "--goal", "1.0", "0.5", "--listen", endpoint, "--timeout", "120"],
             cwd=elsewhere, timeout=300, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Reached the goal (1, 0.5)" in r.stdout
    assert "compiling" not in r.stderr  # warm after amrd warmup
    assert not any(elsewhere.iterdir()) or all(p.name == "maps" for p in elsewhere.iterdir())
