"""The wheel, installed in a fresh venv outside the repository, works from another directory: it
carries every module and data file of the package, the entry points run, the shipped configs,
maps and scenarios load through the package, its declared runtime dependencies are all it needs
(the venv sees those and nothing else: matplotlib is only an extra), and numba compiles a kernel
group into a cache inside the installed location and loads it from there on the next run.

What this leaves to ``python -m bench install``: pip resolving and installing the dependencies
from the index or its cache (a minute or more here), ``amrd warmup`` of every group cold and
``amrd sim --goal`` from that venv (minutes of compiling the same kernels this compiles one group of).
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from conftest import REPO

pytestmark = pytest.mark.slow

#: the smallest kernel group: one cold compile proves the cache works from site-packages
SMALL_GROUP = "RPLIDAR decoder"

#: loads every shipped config, map and scenario by its relative name, as a user's file names it
LOAD_SHIPPED = """
import amrd
from pathlib import Path
from amrd.config import load_config
from amrd.maps.io import load_map
from amrd.paths import DATA_DIR, resolve_data_path
from amrd.sim.obstacles import load_scenario
n = 0
for p in sorted(DATA_DIR.rglob('*.yaml')):
    rel = p.relative_to(DATA_DIR.parent).as_posix()
    where = resolve_data_path(rel)
    assert Path(where).is_relative_to(Path(amrd.__file__).parent), where
    kind = p.parent.name
    if kind == 'maps':
        m = load_map(where)
        assert m.grid.data.size > 0, rel
    elif kind == 'scenarios':
        load_scenario(where)
    else:
        load_config(where)
    n += 1
print(n)
"""


def _run(argv, *, cwd, timeout, env=None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


def package_files() -> set[str]:
    """Every file of the source package a wheel must carry: what git tracks under amrd/ (in a
    checkout without git, every file there but caches and compiled files)."""
    if shutil.which("git"):
        r = subprocess.run(["git", "ls-files", "amrd"], capture_output=True, text=True, cwd=REPO, timeout=60)
        if r.returncode == 0 and r.stdout.strip():
            return set(r.stdout.split())
    root = REPO / "amrd"
    out = set()
    for p in root.rglob("*"):
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".pyc", ".nbi", ".nbc"):
            out.add(p.relative_to(REPO).as_posix())
    return out


def build_wheel(dist: Path) -> Path:
    """The wheel of a copy of the project's files: a checkout's own ``amrd.egg-info`` from an
    earlier build would otherwise list files the package data no longer names."""
    src = dist.parent / "source"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "amrd", src / "amrd", ignore=shutil.ignore_patterns("__pycache__"))
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)], cwd=dist.parent, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "BuildBackendWarning" not in r.stderr and "license" not in r.stderr.lower(), r.stderr
    (wheel,) = dist.glob("amrd-*.whl")
    return wheel


def runtime_distributions() -> list[importlib.metadata.Distribution]:
    """The installed distributions amrd's ``[project.dependencies]`` need, transitively (markers
    evaluated, extras only where a requirement asks for them): none of the test or report tools."""
    found: dict[str, importlib.metadata.Distribution] = {}
    todo: list[tuple[str, tuple[str, ...]]] = [(r, ()) for r in importlib.metadata.requires("amrd") or []]
    while todo:
        line, extras = todo.pop()
        req = Requirement(line)
        if req.marker is not None and not any(req.marker.evaluate({"extra": e}) for e in (*extras, "")):
            continue
        name = canonicalize_name(req.name)
        if name in found:
            continue
        dist = found[name] = importlib.metadata.distribution(req.name)
        todo += [(r, tuple(req.extras)) for r in dist.requires or []]
    return list(found.values())


def dependency_folder(folder: Path) -> Path:
    """A folder with links to the runtime dependencies of amrd installed here (packages, modules
    and their metadata), and nothing else: the fresh venv reads them through a .pth file, so a
    module amrd imports but does not declare fails there as after a user's ``pip install``."""
    folder.mkdir()
    for dist in runtime_distributions():
        site = Path(str(dist.locate_file("")))
        for top in {f.parts[0] for f in dist.files or [] if f.parts and f.parts[0] not in ("..", "__pycache__")}:
            src = site / top
            if src.exists() and not top.endswith(".pth") and not (folder / top).exists():
                (folder / top).symlink_to(src)
    return folder


def fresh_venv(env_dir: Path, wheel: Path, deps: Path) -> Path:
    """A venv with the wheel installed (no pip inside it: this pip installs into it) and the
    runtime dependencies of ``deps``."""
    venv.EnvBuilder(with_pip=False).create(env_dir)
    bin_dir = env_dir / "bin"
    r = _run([sys.executable, "-m", "pip", "--python", str(bin_dir / "python"), "install", "--no-deps", "-q", str(wheel)],
             cwd=env_dir.parent, timeout=300, env=clean_env())
    assert r.returncode == 0, r.stdout + r.stderr
    r = _run([str(bin_dir / "python"), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=env_dir, timeout=60)
    (Path(r.stdout.strip()) / "amrd-dependencies.pth").write_text(f"{deps}\n")
    return bin_dir


def clean_env() -> dict[str, str]:
    """This environment without what would point the new venv back at the checkout or its cache."""
    return {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "PYTHONPATH", "NUMBA_CACHE_DIR")}


@pytest.mark.timeout(600)
def test_wheel_in_a_fresh_venv_carries_the_package_and_compiles_into_its_cache(tmp_path):
    wheel = build_wheel(tmp_path / "dist")
    with zipfile.ZipFile(wheel) as zf:
        in_wheel = {n for n in zf.namelist() if n.startswith("amrd/")}
        entry_points = zf.read(next(n for n in zf.namelist() if n.endswith(".dist-info/entry_points.txt"))).decode()
    missing = package_files() - in_wheel
    assert not missing, f"not in the wheel: {sorted(missing)}"
    assert "amrd = amrd.cli.main:main" in entry_points and "amrctl = amrd.cli.amrctl:main" in entry_points

    env_dir = tmp_path / "venv"
    bin_dir = fresh_venv(env_dir, wheel, dependency_folder(tmp_path / "dependencies"))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = clean_env()

    # the package is the installed one, not this checkout
    r = _run([str(bin_dir / "python"), "-c", "import amrd, importlib.util; print(amrd.__file__); "
              "print(importlib.util.find_spec('matplotlib') is None)"], cwd=elsewhere, timeout=60, env=env)
    where, no_matplotlib = r.stdout.split()
    assert Path(where).is_relative_to(env_dir) and no_matplotlib == "True", r.stdout + r.stderr
    r = _run([str(bin_dir / "python"), "-c", LOAD_SHIPPED], cwd=elsewhere, timeout=120, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert int(r.stdout) == len([p for p in package_files() if p.startswith("amrd/etc/") and p.endswith(".yaml")])
    r = _run([str(bin_dir / "amrd"), "check-config", "etc/amrd.yaml"], cwd=elsewhere, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    r = _run([str(bin_dir / "amrctl"), "--help"], cwd=elsewhere, timeout=60, env=env)
    assert r.returncode == 0 and "status" in r.stdout, r.stdout + r.stderr
    r = _run([str(bin_dir / "amrd"), "experiment", "--runs", "1"], cwd=elsewhere, timeout=120, env=env)
    assert r.returncode == 2 and "pip install 'amrd[report]'" in r.stderr and "--no-plots" in r.stderr, r.stderr

    # cold: this venv had no cache; the second run loads what the first wrote beside the module
    r = _run([str(bin_dir / "amrd"), "warmup", SMALL_GROUP], cwd=elsewhere, timeout=300, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(rf"\[1/1\] {SMALL_GROUP}: [\d.]+ s \([1-9]\d* compiled, 0 from the cache\)", r.stdout), r.stdout
    caches = list(env_dir.rglob("amrd/protocol/rplidar/__pycache__/*.nbi"))
    assert caches, "no numba index beside the installed module"
    r = _run([str(bin_dir / "amrd"), "warmup", SMALL_GROUP], cwd=elsewhere, timeout=120, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"\(0 compiled, [1-9]\d* from the cache\)", r.stdout), r.stdout
    assert not any(elsewhere.iterdir())
