"""Shared fixtures (keep additive: every area uses these)."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from amrd.bus import free_tcp_port  # noqa: F401 - the tests' port helper (from conftest import ...)
from amrd.config.sim import SimConfig

REPO = Path(__file__).resolve().parent.parent
TEST_DATA = REPO / "tests" / "data"  # small recordings the tests read (nothing outside the checkout)
# the occupancy at which a true world's cell blocks the simulated robot and its laser (the sim
# section's), for the tests that build a RayCaster or a RobotPhysics of their own
SIM_OBSTACLE_THRESHOLD = SimConfig().physics.obstacle_threshold
# Hypothesis's timing checks (a deadline per example, "input generation is slow") measure the
# machine, not the code: on two workers beside real-time simulations they fail correct tests.
settings.register_profile("amrd", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("amrd")
# `bench` is a top-level package of the repo (not installed): importable however pytest is run.
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


async def wait_until(pred, timeout_s: float, what="the condition", poll_s: float = 0.02) -> None:
    """Poll ``pred()`` on the event loop until it is true; ``AssertionError`` naming ``what``
    after ``timeout_s`` (the one wait loop of the tests: a bound on everything that waits).
    ``what`` may be a function, called at the timeout: the counters that explain it, as they are then."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what() if callable(what) else what}")
        await asyncio.sleep(poll_s)


async def until_matched(bus, topic: str, timeout_s: float = 30.0, *, query: bool = False,
                        remote_only: bool = False) -> None:
    """Until ``bus``'s zenoh session knows a subscriber of ``topic`` (``query``: a queryable): a
    put or a query sent before then is lost, so a test waits for this rather than for a fixed
    time (zenoh's matching status of a publisher or querier declared for the check only).
    ``remote_only``: a subscriber in another session (the session's own subscribers of the
    topic already match)."""
    import zenoh

    session = bus._session
    if query:
        probe = session.declare_querier(bus.key(topic))
    else:
        probe = session.declare_publisher(bus.key(topic),
                                          allowed_destination=zenoh.Locality.REMOTE if remote_only else None)
    try:
        await wait_until(lambda: probe.matching_status.matching, timeout_s,
                         f"a {'queryable' if query else 'remote subscriber' if remote_only else 'subscriber'} "
                         f"of {topic!r} known to the session")
    finally:
        probe.undeclare()


def grid_planner(grid, *, image=None, **changes):
    """A ``GridPlanner`` of ``grid`` with the shipped ``planner`` and ``robot`` sections, the
    planner's ``changes`` applied and validated (``Section.replaced``): a test names each value it
    changes, the rest is the config's."""
    from amrd.config import AmrdConfig
    from amrd.planning import GridPlanner

    cfg = AmrdConfig()
    return GridPlanner(grid, cfg.planner.replaced(**changes), cfg.robot, image=image)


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
def endpoint() -> str:
    """A fresh loopback zenoh endpoint for one test."""
    return f"tcp/127.0.0.1:{free_tcp_port()}"


@pytest.fixture
def repo_root() -> Path:
    return REPO


@pytest.fixture
def python_exe() -> str:
    return sys.executable


class LoopLag:
    """How late this event loop runs its callbacks while a test measures timing: a heartbeat
    asks to sleep ``period_s`` and records how much later it woke. A device emulator and its
    driver sharing the loop are each late by that much, so a timing bound of a test is the
    physics' bound plus what the machine's load added (measured, not guessed)::

        async with LoopLag() as lag:
            ...
        assert err < 0.002 + 2 * lag.quantile(0.5)
    """

    def __init__(self, period_s: float = 0.002) -> None:
        self.period_s = period_s
        self.lateness_s: list[float] = []
        self._task: asyncio.Task | None = None

    async def _beat(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(self.period_s)
            self.lateness_s.append(max(0.0, loop.time() - t0 - self.period_s))

    async def __aenter__(self) -> LoopLag:
        self._task = asyncio.get_running_loop().create_task(self._beat())
        return self

    async def __aexit__(self, *exc) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task

    def quantile(self, q: float) -> float:
        """The q-quantile of the lateness so far (0 before the first beat)."""
        if not self.lateness_s:
            return 0.0
        xs = sorted(self.lateness_s)
        return xs[min(len(xs) - 1, int(q * len(xs)))]
