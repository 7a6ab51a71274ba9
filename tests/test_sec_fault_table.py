"""The README's fault table names, per fault, the tests that show what the robot does: every
row names at least one, and every test it names exists (a renamed or deleted test breaks this)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FAULTS = ("LiDAR silent", "LiDAR unplugged", "a service crashes", "a critical service fails", "SIGTERM",
          "a non-finite or out-of-bounds value in the config", "an unauthorized command", "a huge or malformed message",
          "full disk")


def _fault_rows() -> dict[str, str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index("| fault | what the robot does | tested by")
    table = text[start:text.index("\n\n", start)].splitlines()[2:]
    return {row.split("|")[1].strip(): row.split("|")[3] for row in table}


def _test_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.name.startswith("test_")}


def test_every_fault_row_names_tests_that_exist():
    rows = _fault_rows()
    for fault in FAULTS:
        assert any(name.startswith(fault) for name in rows), f"the fault table has no row for {fault!r}"
    for fault, cell in rows.items():
        refs = re.findall(r"`(test_\w+\.py)::(test_\w+)`", cell)
        assert refs, f"fault {fault!r}: no test named"
        for file, name in refs:
            path = ROOT / "tests" / file
            assert path.exists(), f"fault {fault!r}: tests/{file} does not exist"
            assert name in _test_names(path), f"fault {fault!r}: tests/{file} has no {name}"
