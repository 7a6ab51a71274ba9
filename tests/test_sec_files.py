"""Nothing lost on a crash or a full disk: files are replaced whole (temp file, fsync, rename).
The full disk is real: the writing process runs with RLIMIT_FSIZE, so the kernel refuses the
write (EFBIG) part-way through, as it would with ENOSPC."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from amrd.fsutil import PartFile, atomic_write_bytes, atomic_writer
from amrd.maps.io import load_map

FULL_DISK_SAVE = textwrap.dedent('''
    import resource, signal, sys
    import numpy as np
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a refused write raises EFBIG instead of killing us
    from amrd.maps.grid import OccupancyGrid
    from amrd.maps.io import save_map
    path = sys.argv[1]
    first = np.zeros((20, 30), np.int8); first[5, 7] = 100
    save_map(OccupancyGrid(first, 0.05, (0.0, 0.0, 0.0)), path)
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))   # the disk fills after 4 kB per file
    rng = np.random.default_rng(0)
    bigger = rng.choice(np.array([0, 100, -1], np.int8), size=(300, 400))
    try:
        save_map(OccupancyGrid(bigger, 0.05, (1.0, 2.0, 0.0)), path)
    except OSError as exc:
        print("refused", exc.errno)
    else:
        print("saved")
''')


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_a_map_resave_on_a_full_disk_leaves_the_previous_map_loadable(tmp_path, fmt):
    path = tmp_path / "office.yaml"
    script = FULL_DISK_SAVE.replace("save_map(OccupancyGrid(", f"save_map(image_format={fmt!r}, grid=OccupancyGrid(")
    script = script.replace("(0.0, 0.0, 0.0)), path)", "(0.0, 0.0, 0.0)), yaml_path=path)").replace(
        "(1.0, 2.0, 0.0)), path)", "(1.0, 2.0, 0.0)), yaml_path=path)")
    r = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] == "refused", r.stdout  # the write really failed
    mf = load_map(path)
    assert mf.grid.data.shape == (20, 30) and mf.grid.data[5, 7] == 100 and mf.grid.origin[:2] == (0.0, 0.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["office.yaml", f"office.{fmt}"])  # no temp file left


def test_a_failed_write_keeps_the_old_file_and_a_good_one_replaces_it(tmp_path):
    f = tmp_path / "runs.json"
    atomic_write_bytes(f, b"old")
    with pytest.raises(RuntimeError):
        with atomic_writer(f) as fh:
            fh.write(b"half of the new")
            raise RuntimeError("crash in the middle")
    assert f.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["runs.json"]
    f.chmod(0o640)
    with atomic_writer(f, "w", encoding="utf-8") as fh:
        fh.write("new")
    assert f.read_text() == "new" and (f.stat().st_mode & 0o777) == 0o640  # the mode is kept


def test_a_stream_is_named_part_until_it_is_closed_cleanly(tmp_path):
    f = tmp_path / "drive.mcap"
    f.write_bytes(b"the previous recording")
    cut = PartFile(f)
    cut.file.write(b"half a recording")
    cut.file.flush()
    assert f.read_bytes() == b"the previous recording" and (tmp_path / "drive.mcap.part").read_bytes() == b"half a recording"
    cut.abandon()  # a failed write or a kill: the .part stays, the old file too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive.mcap", "drive.mcap.part"]
    with pytest.raises(ValueError, match="abandoned"):
        cut.close()
    with PartFile(f) as whole:
        whole.file.write(b"a whole recording")
    assert f.read_bytes() == b"a whole recording" and [p.name for p in tmp_path.iterdir()] == ["drive.mcap"]


async def test_an_experiment_killed_mid_way_keeps_its_finished_runs_on_disk(tmp_path, monkeypatch):
    import amrd.experiment.runner as runner
    from amrd.experiment.recorder import RunRecord

    async def run_once(cfg, opts, T, run, **kw):  # a sim run stands in: the runner's writes are under test
        if run == 1:
            raise MemoryError("the process dies in the second run")
        return RunRecord(meta={"T_m": T, "run": run, "reason": "reached", "reached": True})

    monkeypatch.setattr(runner, "run_once", run_once)
    opts = runner.ExperimentOptions(thresholds=(0.25,), runs=3, out=str(tmp_path))
    with pytest.raises(MemoryError):
        await runner.run_experiment(opts)
    kept = RunRecord.load(tmp_path / "runs", "run_T0.25_r0")
    assert kept.meta["run"] == 0 and kept.meta["reason"] == "reached"
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["run_T0.25_r0.json", "run_T0.25_r0.npz"]
