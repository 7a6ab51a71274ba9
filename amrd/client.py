"""Python API for programs that talk to a robot running amrd (``amrctl`` is built on it).

    import asyncio
    from amrd.client import RobotClient

    async def main():
        async with RobotClient("tcp/127.0.0.1:7447", robot_id="amr1") as robot:
            print(await robot.status())
            goal = await robot.set_goal(4.0, 3.2)            # raises GoalRefused with the reason
            async for pose in robot.subscribe("pose"):
                print(f"{pose.x:.2f} {pose.y:.2f} {pose.theta:.2f}")

    asyncio.run(main())

The client opens a zenoh session in client mode connected to the daemon (the daemon is the hub;
peers do not relay for each other). Errors are typed: ``NotConnected`` (nothing listens at the
endpoint), ``BusTimeout`` (no reply in time), ``GoalRefused`` (the planner said no, with why),
``RequestFailed`` (any other ``ok: false`` reply).
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, AsyncIterator

from .bus import DEFAULT_ENDPOINT, Bus, BusClosed, BusError, BusTimeout, NotConnected, Subscription
from .messages import KeyboardCommand, Message, Pose
from .validation import as_finite

__all__ = ["RobotClient", "BusError", "BusTimeout", "NotConnected", "GoalRefused", "RequestFailed", "DEFAULT_ENDPOINT"]


class RequestFailed(BusError):
    """The daemon answered ``{"ok": false, "error": ...}``; ``reply`` holds the whole answer."""

    def __init__(self, topic: str, reply: dict[str, Any]) -> None:
        self.topic = topic
        self.reply = reply
        super().__init__(f"{topic}: {reply.get('error') or 'refused without a reason'}")


class GoalRefused(RequestFailed):
    """The planner refused the goal (off the map, in an obstacle, no path, not localized ...)."""


def _finite(name: str, v: float) -> float:
    f = as_finite(v)
    if f is None:
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return f


class RobotClient:
    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, robot_id: str = "amr1", *, key_prefix: str = "amr",
                 timeout: float = 2.0, cert_file: str | None = None, key_file: str | None = None,
                 ca_file: str | None = None) -> None:
        """``endpoint`` ``tls/HOST:PORT`` needs ``ca_file`` (the CA of the robot's certificate) and,
        for a daemon with mutual TLS, this client's ``cert_file``/``key_file`` (``amrd certs issue``)."""
        if not timeout > 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}")
        self.endpoint = endpoint
        self.robot_id = robot_id
        self.key_prefix = key_prefix
        self.timeout = float(timeout)
        self.tls_files = {"cert_file": cert_file, "key_file": key_file, "ca_file": ca_file}
        self._bus: Bus | None = None
        self._pose_sub: Subscription[Pose] | None = None

    # --- connection -----------------------------------------------------------------------
    async def connect(self) -> "RobotClient":
        """Open the session; ``NotConnected`` at once when nothing listens at the endpoint."""
        if self._bus is None:
            # zenoh.open may wait on a TCP connect to a remote host: keep it off the loop.
            self._bus = await asyncio.to_thread(Bus.client, self.endpoint, robot_id=self.robot_id,
                                                key_prefix=self.key_prefix, query_timeout_s=self.timeout,
                                                **self.tls_files)
        return self

    async def close(self) -> None:
        if self._bus is not None:
            bus, self._bus = self._bus, None
            self._pose_sub = None
            bus.close()

    async def __aenter__(self) -> "RobotClient":
        return await self.connect()

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    @property
    def bus(self) -> Bus:
        if self._bus is None:
            raise NotConnected(f"not connected to {self.endpoint}: call 'await client.connect()' (or use 'async with')")
        return self._bus

    # --- requests -------------------------------------------------------------------------
    async def request(self, topic: str, request: dict[str, Any] | None = None, timeout: float | None = None,
                      refused: type[RequestFailed] = RequestFailed) -> dict[str, Any]:
        reply = await self.bus.query(topic, request or {}, timeout=timeout or self.timeout)
        if reply.get("ok") is not True:
            raise refused(topic, reply)
        return reply

    async def set_goal(self, x: float, y: float, theta: float | None = None, *, timeout: float | None = None) -> dict[str, Any]:
        """Send a goal in the map frame; the reply (goal id, path length, ...) or ``GoalRefused``."""
        req: dict[str, Any] = {"op": "set", "x": _finite("x", x), "y": _finite("y", y)}
        if theta is not None:
            req["theta"] = _finite("theta", theta)
        return await self.request("goal", req, timeout, GoalRefused)

    async def cancel_goal(self, *, timeout: float | None = None) -> dict[str, Any]:
        return await self.request("goal", {"op": "cancel"}, timeout, GoalRefused)

    async def goal_status(self, *, timeout: float | None = None) -> dict[str, Any]:
        return await self.request("goal", {"op": "status"}, timeout)

    async def status(self, service: str | None = None, *, timeout: float | None = None) -> dict[str, Any]:
        """The daemon's ``status``: every service's state, restarts, last error and counters."""
        return await self.request("status", {"service": service} if service else {}, timeout)

    async def save_map(self, name: str, *, timeout: float | None = None) -> dict[str, Any]:
        """Ask the scan matcher (mapping mode) to write NAME.pgm/NAME.yaml."""
        if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
            raise ValueError(f"map name must be a plain file name without '/', got {name!r}")
        return await self.request("map/save", {"name": name}, timeout or max(self.timeout, 10.0))

    # --- topics ---------------------------------------------------------------------------
    async def pose(self, *, timeout: float | None = None) -> Pose:
        """The newest continuous pose in ``map`` (topic ``pose``); waits for one if none yet."""
        if self._pose_sub is None or self._pose_sub.closed:
            self._pose_sub = self.bus.subscribe("pose", Pose, maxsize=1)
        latest = self._pose_sub.latest()
        if latest is not None:
            return latest
        t = timeout or self.timeout
        try:
            return await self._pose_sub.get(timeout=t)
        except asyncio.TimeoutError:
            raise BusTimeout(f"no pose received on 'pose' within {t:g} s (is amcl running and localized?)") from None

    async def subscribe(self, topic: str, msg_type: type[Message] = Message, *, maxsize: int = 16) -> AsyncIterator[Message]:
        """Decoded messages on ``topic`` (wildcards allowed) until the client closes."""
        sub = self.bus.subscribe(topic, msg_type, maxsize=maxsize)
        try:
            while True:
                try:
                    yield await sub.get()
                except BusClosed:
                    return
        finally:
            sub.close()

    def subscription(self, topic: str, msg_type: type[Message] | None = Message, *, maxsize: int = 16) -> Subscription[Any]:
        """The underlying subscription (``get_item`` gives the topic too; msg_type None: raw bytes)."""
        return self.bus.subscribe(topic, msg_type, maxsize=maxsize)

    def send_keyboard(self, linear: int, angular: int) -> None:
        """Seed §3.1.1 keyboard command on ``cmd/keyboard``: linear and angular each -1, 0 or 1."""
        # A remote tool does not share the daemon's clock: wall time is the only common ground.
        msg = KeyboardCommand(stamp=time.time(), linear=int(linear), angular=int(angular))
        self.bus.publish("cmd/keyboard", msg)
