"""Shared fixtures (keep additive: every area uses these)."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"  # CI clones the repo with shared/ beside it
# `bench` is a top-level package of the repo (not installed): importable however pytest is run.
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def free_tcp_port() -> int:
    """A TCP port that was free a moment ago (bind port 0 and read what the kernel picked)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(p: subprocess.Popen, timeout_s: float) -> None:
    """Stop a daemon the test started, as systemd would: SIGTERM, then SIGKILL after timeout_s."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


@pytest.fixture
def free_port() -> int:
    return free_tcp_port()


@pytest.fixture
def endpoint(free_port: int) -> str:
    """A fresh loopback zenoh endpoint for one test."""
    return f"tcp/127.0.0.1:{free_port}"


@pytest.fixture
def repo_root() -> Path:
    return REPO


@pytest.fixture
def python_exe() -> str:
    return sys.executable
