"""A service waiting on a subscription stops at once, even when a message arrives in the same
loop iteration as the cancellation (asyncio.wait_for on Python 3.11 swallows that cancellation,
CPython gh-86296; the daemon would then wait out its stop timeout)."""

from __future__ import annotations

import asyncio

from amrd.bus import Bus
from amrd.config import AmrdConfig, BusConfig
from amrd.messages import Pose


async def test_get_with_timeout_honours_a_cancellation_that_races_a_message(endpoint):
    bus = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    try:
        sub = bus.subscribe("odom", Pose, maxsize=4)
        loop = asyncio.get_running_loop()
        swallowed = 0
        for _ in range(20):
            task = asyncio.create_task(sub.get(timeout=5.0))
            await asyncio.sleep(0)  # the task now waits on its future
            assert sub._waiter is not None
            # the message lands and the stop arrives in the same iteration
            sub._waiter.set_result(None)
            task.cancel()
            try:
                await asyncio.wait_for(asyncio.shield(task), 1.0)
                swallowed += 1
            except asyncio.CancelledError:
                pass
            if not task.done():
                task.cancel()
            while sub._queue:
                sub._queue.popleft()
        assert swallowed == 0, f"{swallowed} of 20 cancellations were swallowed"
        assert loop.is_running()
    finally:
        bus.close()
