"""``amrd run`` refusing a sim config, and journal priorities when stdout is the journal's
stream socket (a real AF_UNIX stream socket named by JOURNAL_STREAM, as systemd sets it up)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

from amrd.cli.run import needs_simulated_world
from amrd.config import AmrdConfig, load_config
from amrd.paths import resolve_data_path


def test_amrd_run_refuses_a_sim_config_naming_amrd_sim(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    r = subprocess.run([sys.executable, "-m", "amrd", "run", "--config", "etc/sim.yaml"], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path, env=env)  # outside the repo: the shipped file
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "amrd run: etc/sim.yaml needs the simulated world (service sim_world runs the simulated world; "
        "mcu.i2c.backend: sim (the simulated I2C bus)): run it with `amrd sim --config etc/sim.yaml`"]
    assert r.stdout == ""
    assert needs_simulated_world(load_config(resolve_data_path("etc/amrd.yaml"))) == []
    assert needs_simulated_world(AmrdConfig(services=["map_server"])) == []


LOG_SCRIPT = """
import logging
from amrd.log import configure_logging, get_logger
configure_logging("debug", "auto")
log = get_logger("amrd.test", service="lidar")
log.debug("scan_rate", hz=10.0)
log.info("lidar_started")
log.warning("lidar_link_lost")
log.error("lidar_failed", error="no device")
try:
    1 / 0
except ZeroDivisionError:
    log.exception("lidar_crashed")
logging.getLogger("asyncio").error("Task exception was never retrieved")
"""


def _run_logging(journal_stream: str | None) -> list[str]:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    st = os.fstat(theirs.fileno())
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    if journal_stream is not None:
        env["JOURNAL_STREAM"] = journal_stream.format(dev=st.st_dev, ino=st.st_ino)
    with ours, theirs:
        p = subprocess.Popen([sys.executable, "-c", LOG_SCRIPT], stdout=theirs, env=env)
        theirs.close()
        data = b""
        while chunk := ours.recv(65536):
            data += chunk
        assert p.wait(timeout=60) == 0
    return data.decode().splitlines()


def test_journal_lines_carry_their_syslog_priority():
    lines = _run_logging("{dev}:{ino}")
    assert [line[:3] for line in lines] == ["<7>", "<6>", "<4>", "<3>", "<3>", "<3>"], lines
    events = [json.loads(line[3:]) for line in lines]  # after the prefix: the same JSON object
    assert [e["event"] for e in events[:5]] == ["scan_rate", "lidar_started", "lidar_link_lost", "lidar_failed", "lidar_crashed"]
    assert "ZeroDivisionError" in events[4]["exception"] and events[0]["service"] == "lidar"


def test_no_prefix_when_stdout_is_not_the_journal():
    for value in (None, "{dev}:1", "garbage"):  # unset, another socket (inherited variable), malformed
        lines = _run_logging(value)
        assert len(lines) == 6 and all(line.startswith("{") for line in lines), (value, lines[:2])
