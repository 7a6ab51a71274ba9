"""Start-up time of ``amrd sim`` (figures, never pass/fail), with a cold and a warm numba cache.

For each case ``amrd sim`` (no goal) is started as a process with its own ``NUMBA_CACHE_DIR``
(an empty folder: cold; the folder the cold run filled: warm) and a real ``NOTIFY_SOCKET`` (an
AF_UNIX datagram socket, as systemd gives a ``Type=notify`` unit). Two times from the launch:

* first line: the first line the process prints on stdout or stderr (cold: "compiling ...
  (first run only)"; warm: the start line, after every service started) -- how long an operator
  looks at a silent terminal;
* READY=1: the daemon's notification that every service runs -- when systemd considers it up.

The process is then stopped with SIGTERM. Warm runs are repeated (``--warm-runs``) and the
median is printed with the spread. The cold case compiles every kernel (minutes on a Jetson).

Run: ``python -m bench startup`` or ``python bench/bench_startup.py [--warm-runs N]``.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from amrd.bus import free_tcp_port

REPO = Path(__file__).resolve().parents[1]


def start_once(cache_dir: str, timeout_s: float) -> tuple[float, str, float]:
    """(seconds to the first line, that line, seconds to READY=1) of one ``amrd sim`` start."""
    with tempfile.TemporaryDirectory() as tmp:
        sock_path = os.path.join(tmp, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(sock_path)
        sock.settimeout(0.2)
        env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir, "NOTIFY_SOCKET": sock_path, "PYTHONUNBUFFERED": "1"}
        first: list[tuple[float, str]] = []
        lock = threading.Lock()
        t0 = time.monotonic()
        p = subprocess.Popen([sys.executable, "-m", "amrd", "sim", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}",
                              "--log-level", "warning"], cwd=tmp, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)

        def reader(stream) -> None:
            for line in stream:
                with lock:
                    if not first:
                        first.append((time.monotonic() - t0, line.strip()))

        threads = [threading.Thread(target=reader, args=(s,), daemon=True) for s in (p.stdout, p.stderr)]
        for t in threads:
            t.start()
        ready = None
        try:
            while ready is None:
                if time.monotonic() - t0 > timeout_s:
                    raise RuntimeError(f"no READY=1 within {timeout_s:g} s")
                if p.poll() is not None:
                    raise RuntimeError(f"amrd sim exited {p.returncode} before READY=1")
                try:
                    msg = sock.recv(4096).decode()
                except TimeoutError:
                    continue
                if "READY=1" in msg.split("\n"):
                    ready = time.monotonic() - t0
        finally:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
            sock.close()
        for t in threads:
            t.join(5)
        line_t, line = first[0] if first else (float("nan"), "")
        return line_t, line, ready


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warm-runs", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=1200.0, help="per start (s); the cold one compiles everything")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as cache:
        cold = start_once(cache, args.timeout)
        warm = [start_once(cache, args.timeout) for _ in range(max(1, args.warm_runs))]
    print("amrd sim start-up (etc/sim.yaml, no goal), seconds from the process launch")
    print(f"{'numba cache':<14} {'first line':>11} {'READY=1':>9}   first line printed")
    print(f"{'cold':<14} {cold[0]:>11.1f} {cold[2]:>9.1f}   {cold[1][:90]}")
    firsts = [w[0] for w in warm]
    readies = [w[2] for w in warm]
    print(f"{'warm (median)':<14} {statistics.median(firsts):>11.1f} {statistics.median(readies):>9.1f}   {warm[0][1][:90]}")
    print(f"warm runs: {len(warm)}, first line {min(firsts):.1f}-{max(firsts):.1f} s, READY=1 {min(readies):.1f}-{max(readies):.1f} s; "
          f"cold/warm READY ratio {cold[2] / statistics.median(readies):.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
