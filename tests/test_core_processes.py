"""Two real processes on loopback: ``amrd run`` and ``amrctl`` / a client session.

The daemon runs the ``crashy`` test service (configured by environment variables, as in a
subprocess there is no ctx.extras).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from amrd.bus import Bus

from conftest import stop_process

REPO = Path(__file__).resolve().parent.parent


def write_config(tmp_path: Path, endpoint: str, services: list[str]) -> Path:
    f = tmp_path / "amrd-test.yaml"
    f.write_text(
        f"services: [{', '.join(services)}]\n"
        f"bus:\n  listen: [{endpoint}]\n"
        "logging:\n  level: info\n"
        "supervisor:\n  backoff_initial_s: 0.05\n  backoff_max_s: 0.2\n  max_restarts: 1000\n"
        "  health_period_s: 0.2\n  stop_timeout_s: 1.0\n")
    return f


@contextlib.contextmanager
def daemon_process(config: Path, log_path: Path, **env: str):
    e = {**os.environ, "PYTHONUNBUFFERED": "1", **env}
    e.pop("NOTIFY_SOCKET", None)
    with open(log_path, "w") as log:
        p = subprocess.Popen([sys.executable, "-m", "amrd", "run", "--config", str(config)],
                             stdout=log, stderr=subprocess.STDOUT, env=e, cwd=REPO)
    try:
        yield p
    finally:
        stop_process(p, 10)


def amrctl(endpoint: str, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "amrd.cli.amrctl", "--connect", endpoint, "--retries", "20",
                           "--retry-delay", "0.25", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


def log_events(log_path: Path) -> list[dict]:
    out = []
    for line in log_path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def test_daemon_and_amrctl_status_tap_and_sigterm(tmp_path, endpoint):
    cfg = write_config(tmp_path, endpoint, ["crashy"])
    log = tmp_path / "daemon.log"
    with daemon_process(cfg, log, AMRD_CRASHY_AFTER_S="0.3") as proc:
        r = amrctl(endpoint, "status", "--json")  # retries until the daemon listens
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["services"]["crashy"]["state"] in ("running", "restarting", "starting")

        # the crashing service is restarted and its health shows the restart count
        r = amrctl(endpoint, "tap", "health/crashy", "--count", "12", "--duration", "15")
        assert r.returncode == 0, r.stderr
        lines = r.stdout.splitlines()
        assert len(lines) == 12 and all(line.startswith("health/crashy") and "amrd/Health" in line for line in lines)
        restarts = [json.loads(line.split("amrd/Health", 1)[1])["restarts"] for line in lines]
        assert restarts == sorted(restarts) and restarts[-1] >= 2, restarts
        assert " Hz " in lines[-1] and "-- Hz" not in lines[-1]  # the per-topic rate is shown once known

        r = amrctl(endpoint, "status")
        assert r.returncode == 0
        row = next(line for line in r.stdout.splitlines() if line.startswith("crashy"))
        assert int(row.split()[2]) >= 2 and "CrashyCrash: crashing on purpose after 0.3 s" in row

        # a refused / unanswered request: non-zero exit with the error text
        r = amrctl(endpoint, "goal", "1", "2")
        assert r.returncode == 1 and "nobody serves 'goal'" in r.stderr

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    events = log_events(log)
    names = [e["event"] for e in events]
    assert "daemon_ready" in names and names[-1] == "daemon_stopped"
    crash = next(e for e in events if e["event"] == "service_crashed")
    assert "Traceback" in crash["exception"] and "CrashyCrash" in crash["exception"]


def test_amrctl_when_the_daemon_is_down(endpoint):
    """Each connection attempt fails at once (no scouting or connect wait): the time from the
    first attempt's "retrying" line to the last attempt's error is the two later attempts and
    two 0.1 s delays, normally about 0.2 s. The interpreter's start and the first session's
    runtime (seconds on a loaded machine) come before the first line and are not in it."""
    p = subprocess.Popen([sys.executable, "-m", "amrd.cli.amrctl", "--connect", endpoint, "--retries", "2",
                          "--retry-delay", "0.1", "status"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        lines = []  # (arrival, line); Python's stderr is line-buffered, so each comes as printed
        for line in p.stderr:
            lines.append((time.monotonic(), line.rstrip("\n")))
        assert p.wait(timeout=60) == 1
    finally:
        stop_process(p, 5)
    text = [line for _, line in lines]
    assert sum("retrying in 0.1 s" in line for line in text) == 2, text
    assert f"cannot reach {endpoint}" in text[-1], text
    first = next(t for t, line in lines if "retrying in" in line)
    took = lines[-1][0] - first
    assert took < 3.0, f"two more attempts and two 0.1 s delays took {took:.2f} s: {text}"


async def test_random_bytes_on_every_subscribed_topic(tmp_path, endpoint):
    """Fuzz every subscription the daemon declared (listed by its status reply): it keeps running,
    nothing crashes, and each subscription counts exactly the malformed payloads it got. (The
    same against the full sim daemon: test_core_fuzz_sim.py.) Also: a second daemon on the
    same port exits with a clear error."""
    cfg = write_config(tmp_path, endpoint, ["crashy"])
    per_topic = 50
    with daemon_process(cfg, tmp_path / "daemon.log", AMRD_CRASHY_AFTER_S="never") as proc:
        r = await asyncio.to_thread(amrctl, endpoint, "status")
        assert r.returncode == 0, r.stderr
        # a second daemon on the same port exits at once, naming the endpoint
        r = await asyncio.to_thread(subprocess.run, [sys.executable, "-m", "amrd", "run", "--config", str(cfg)],
                                    capture_output=True, text=True, timeout=60, cwd=REPO)
        assert r.returncode == 1
        assert f"cannot listen on {endpoint}: address already in use" in r.stdout
        client = Bus.client(endpoint)
        try:
            before = await client.query("status", {}, timeout=5)
            subs = [s for s in before["subscriptions"] if s["decodes"]]
            assert subs, "the daemon declared no decoding subscription"
            rng = __import__("random").Random(7)
            for s in subs:
                # a wildcard subscription is hit on a concrete key it matches
                topic = s["topic"].replace("**", "fuzz/deep").replace("*", "fuzz")
                for _i in range(per_topic):
                    client.publish_bytes(topic, rng.randbytes(rng.randint(0, 300)))
            t_end = time.monotonic() + 10
            while True:
                after = await client.query("status", {}, timeout=5)
                counts = {(s["owner"], s["topic"]): s["decode_errors"] for s in after["subscriptions"]}
                if all(counts.get((s["owner"], s["topic"]), 0) - s["decode_errors"] >= per_topic for s in subs):
                    break
                assert time.monotonic() < t_end, (counts, subs)
                await asyncio.sleep(0.1)
            for s in subs:
                assert counts[(s["owner"], s["topic"])] - s["decode_errors"] == per_topic
            assert all(h["state"] == "running" and h["restarts"] == 0 for h in after["services"].values()), after["services"]
            assert after["daemon"]["counters"]["bus.callback_errors"] == 0
            assert any(k.endswith(".decode_errors") and v >= per_topic for k, v in after["daemon"]["counters"].items())
            # one reply's per-topic totals are never behind the subscriptions' counts they sum,
            # while zenoh's threads go on counting (a total read before the counts fell behind
            # them: a locked full suite once saw no topic at 50 with every subscription there)
            topic = next(s["topic"] for s in subs if not any(c in s["topic"] for c in "*$?#"))
            flooding = threading.Event()

            def flood() -> None:
                r = __import__("random").Random(8)
                while not flooding.is_set():
                    client.publish_bytes(topic, r.randbytes(r.randint(0, 300)))
                    time.sleep(0.0002)

            flooder = threading.Thread(target=flood, daemon=True)
            flooder.start()
            behind = []
            try:
                for _ in range(60):
                    reply = await client.query("status", {}, timeout=5)
                    totals = reply["daemon"]["counters"]
                    for key in ("decode_errors", "received"):
                        summed: dict[str, int] = {}
                        for sub in reply["subscriptions"]:
                            if not any(c in sub["topic"] for c in "*$?#"):
                                summed[sub["topic"]] = summed.get(sub["topic"], 0) + sub[key]
                        behind += [(t, key, totals.get(f"bus.{t}.{key}", 0), n) for t, n in summed.items()
                                   if totals.get(f"bus.{t}.{key}", 0) < n]
            finally:
                flooding.set()
                flooder.join(timeout=10)
            assert not behind, f"(topic, counter, the daemon's total, the subscriptions' sum): {behind[:5]}"
        finally:
            client.close()
        assert proc.poll() is None
