"""The bench runner: discovery and isolation (no benchmark is run here)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bench.__main__ import discover, main

REPO = Path(__file__).resolve().parent.parent


def test_discovers_every_bench_module_and_filters():
    names = discover([])
    assert "bus" in names
    assert names == sorted(p.stem[len("bench_"):] for p in (REPO / "bench").glob("bench_*.py"))
    assert discover(["bu"]) == [n for n in names if "bu" in n]
    assert discover(["no-such-bench"]) == []
    # a filter that names a bench exactly selects that one, not every bench containing it
    assert discover(["slam"]) == ["slam"] and "slam_loop" in discover(["sla"]) and "slam" in discover(["sla"])


def test_unknown_filter_is_an_error(capsys):
    assert main(["no-such-bench"]) == 2
    assert "no bench matches ['no-such-bench']; available:" in capsys.readouterr().err


def test_list():
    r = subprocess.run([sys.executable, "-m", "bench", "--list"], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0 and "bus" in r.stdout.split()
