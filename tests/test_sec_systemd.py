"""The shipped systemd unit: hardened (devices, system calls, address families) and scored by
systemd's own judge, ``systemd-analyze security --offline``, below 4 ("OK")."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from conftest import REPO

UNIT = REPO / "systemd" / "amrd.service"


def settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith("#") and not line.startswith("["):
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_the_unit_restricts_devices_syscalls_and_sockets():
    s = settings()
    assert s["DevicePolicy"] == ["closed"]
    assert {"char-ttyUSB rw", "char-ttyTHS rw", "char-i2c rw"} <= set(s["DeviceAllow"])
    assert "@system-service" in s["SystemCallFilter"]
    assert s["RestrictAddressFamilies"] == ["AF_UNIX AF_INET AF_INET6 AF_NETLINK"]
    assert s["CapabilityBoundingSet"] == [""] and s["NoNewPrivileges"] == ["yes"]
    assert s["User"] == ["amrd"] and s["Type"] == ["notify"] and s["WatchdogSec"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_security_scores_it_below_4():
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", "--threshold=39", str(UNIT)],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout)
    assert m is not None, r.stdout[-2000:] + r.stderr
    assert float(m.group(1)) < 4.0 and r.returncode == 0, m.group(0)
