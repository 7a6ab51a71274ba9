"""``amrd warmup`` and the first-run notice, in subprocesses with their own empty numba cache
(``NUMBA_CACHE_DIR`` is read when numba is imported). The RPLIDAR decoder is the smallest group
(a few seconds to compile here)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from amrd.warmup import GROUPS, groups


def _run(cache_dir, *argv: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.timeout(400)  # three interpreters, one of them compiling (minutes on a loaded 2-core machine)
def test_first_run_notice_compiles_into_the_cache_then_warmup_and_the_notice_load_from_it(tmp_path):
    """One cold compile (the kernels are the same whoever compiles them; ``amrd warmup``'s cold
    line is checked from an installed wheel in test_core_wheel_install)."""
    cache = tmp_path / "numba"
    # the notice of amrd sim / plan / slam: said while compiling ...
    code = ("from amrd.warmup import announce_first_run, groups\n"
            "announce_first_run('amrd test', groups('RPLIDAR decoder'), print)\n")
    r = _run(cache, "-c", code)
    lines = r.stdout.splitlines()
    assert r.returncode == 0 and len(lines) == 2, r.stdout + r.stderr
    assert lines[0].startswith("amrd test: compiling the RPLIDAR decoder kernels [1/1] (first run only")
    assert re.match(r"amrd test: compiled RPLIDAR decoder: [\d.]+ s \([1-9]\d* compiled", lines[1]), lines[1]
    assert any(cache.rglob("*.nbi")), "nothing was written to NUMBA_CACHE_DIR"

    # ... amrd warmup then loads what it wrote, and names the cache ...
    r = _run(cache, "-m", "amrd", "warmup", "RPLIDAR decoder")
    assert r.returncode == 0, r.stderr
    assert f"({cache})" in r.stdout
    m = re.search(r"\[1/1\] RPLIDAR decoder: [\d.]+ s \((\d+) compiled, (\d+) from the cache\)", r.stdout)
    assert m and int(m.group(1)) == 0 and int(m.group(2)) > 0, r.stdout

    # ... and the notice is silent once cached
    r = _run(cache, "-c", code)
    assert r.returncode == 0 and r.stdout == "", r.stdout + r.stderr


def test_warmup_refuses_an_unknown_group_naming_the_known_ones():
    r = subprocess.run([sys.executable, "-m", "amrd", "warmup", "slma"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "unknown kernel group(s) ['slma']" in r.stderr and "scan matcher" in r.stderr
    with pytest.raises(ValueError, match="unknown kernel group"):
        groups("planer")


def test_every_module_with_a_numba_kernel_is_in_a_group():
    """A new @njit module that no group warms up would compile silently at the first start."""
    import pathlib

    root = pathlib.Path(__file__).resolve().parent.parent / "amrd"
    with_kernels = {".".join(p.relative_to(root.parent).with_suffix("").parts)
                    for p in root.rglob("*.py") if re.search(r"^@(numba\.)?njit", p.read_text(encoding="utf-8"), re.M)}
    covered = {m for g in GROUPS for m in g.modules}
    # the AMCL reference implementation is a test oracle; no service runs it
    assert with_kernels - covered - {"amrd.amcl.reference"} == set()
