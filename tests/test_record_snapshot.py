"""amrctl snapshot: the newest map, scan, pose, path and particles from a real bus in one PNG,
read back by Pillow."""

from __future__ import annotations

import asyncio
import io
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from amrd.record.snapshot import render

from conftest import free_tcp_port
from test_record_mcap import publisher_bus, publishing
from test_record_view import _messages


def test_render_draws_every_layer_into_a_png():
    msgs = dict(_messages(3))
    png = render(msgs, title="test")
    img = Image.open(io.BytesIO(png))
    assert img.format == "PNG" and img.size[0] > 400
    blank = render({}, title="test")
    assert len(png) > len(blank)


@pytest.mark.timeout(60)
async def test_amrctl_snapshot_of_a_live_bus(tmp_path):
    out = tmp_path / "snap.png"
    async with publisher_bus() as (endpoint, bus), publishing(bus, _messages):
        proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "amrd.cli.amrctl", "--connect", endpoint,
                                                    "snapshot", str(out), "--wait", "2",
                                                    stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        sout, serr = await asyncio.wait_for(proc.communicate(), 45)
    assert proc.returncode == 0, serr.decode()
    for topic in ("map", "scan", "pose", "amcl/particles", "path"):
        assert topic in sout.decode()
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] > 300 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # a picture, not a blank page


def test_snapshot_without_a_daemon_says_so(tmp_path):
    p = subprocess.run([sys.executable, "-m", "amrd.cli.amrctl", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                        "snapshot", str(tmp_path / "x.png")], capture_output=True, text=True, timeout=30)
    assert p.returncode != 0 and p.stderr.strip()
    assert not (tmp_path / "x.png").exists()
