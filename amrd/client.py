"""Python API for programs that talk to a robot running amrd (``amrctl`` is built on it).

    import asyncio
    from amrd.client import RobotClient

    async def main():
        async with RobotClient("tcp/127.0.0.1:7447", robot_id="amr1") as robot:
            print(await robot.status())
            goal = await robot.set_goal(4.0, 3.2)            # raises GoalRefused with the reason
            done = await robot.navigate(4.0, 3.2)            # waits: the final NavStatus, or GoalFailed(reason)
            async for fb in robot.feedback():                # NavFeedback of the active goal until it ends
                print(fb.state, f"{fb.distance_left_m:.2f} m left")
            async for pose in robot.subscribe("pose"):
                print(f"{pose.x:.2f} {pose.y:.2f} {pose.theta:.2f}")

    asyncio.run(main())

Scripts that are not async, and notebooks (where a loop already runs and ``asyncio.run``
fails), use ``RobotClientSync``: the same methods, blocking.

The client opens a zenoh session in client mode connected to the daemon (the daemon is the hub;
peers do not relay for each other). Errors are typed: ``NotConnected`` (nothing listens at the
endpoint), ``BusTimeout`` (no reply in time), ``GoalRefused`` (the navigator or planner said no,
with why), ``GoalFailed`` (an accepted goal ended ``failed`` or ``cancelled``: ``reason`` is the
navigator's word, e.g. ``blocked``), ``RequestFailed`` (any other ``ok: false`` reply: its typed
``Refusal`` as ``.refusal``, with ``.reason``, the request ``.field`` at fault and ``.detail``).
"""

from __future__ import annotations

import asyncio
import functools
import math
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

from .bus import (
    DEFAULT_ENDPOINT,
    PUBLISHER_TOKEN,
    SERVER_TOKEN,
    Bus,
    BusClosed,
    BusError,
    BusTimeout,
    NotConnected,
    Subscription,
)
from .messages import KeyboardCommand, Message, Pose
from .messages import queries as q
from .messages.base import DecodeError
from .messages.types import NavFeedback, NavStatus
from .validation import require_finite

R = TypeVar("R", bound=Message)

__all__ = ["RobotClient", "RobotClientSync", "TopicInfo", "BusError", "BusTimeout", "NotConnected", "GoalRefused", "GoalFailed",
           "RequestFailed", "DEFAULT_ENDPOINT"]


class RequestFailed(BusError):
    """The daemon refused: ``refusal`` is its ``Refusal`` (``reason`` the word to branch on,
    ``field`` the request field at fault or None, ``detail`` the server's extras), ``reply``
    the wire map it came in."""

    def __init__(self, topic: str, reply: dict[str, Any]) -> None:
        self.topic = topic
        self.reply = reply
        self.refusal = q.Refusal.of(reply)
        self.reason = self.refusal.reason
        self.field = self.refusal.field
        self.detail = self.refusal.detail or {}
        error = self.refusal.error
        super().__init__(error if error.startswith(f"{topic}: ") else f"{topic}: {error}")


class GoalFailed(BusError):
    """An accepted goal ended ``failed`` or ``cancelled``; ``reason`` is the navigator's word
    (``blocked``, ``no_path``, ``pose_lost``, ``preempted``, ...), ``status`` the final NavStatus."""

    def __init__(self, status: NavStatus) -> None:
        self.status = status
        self.goal_id = status.goal_id
        self.state = status.state
        self.reason = status.reason or status.state
        detail = f": {status.detail}" if status.detail and status.detail != self.reason else ""
        super().__init__(f"goal {status.goal_id} {status.state}: {self.reason}{detail}")


class GoalRefused(RequestFailed):
    """The planner refused the goal (off the map, in an obstacle, no path, not localized ...)."""


_finite = require_finite


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    type: str          # schema of the last message seen ("" if none in the window)
    rate_hz: float     # measured over the window
    messages: int      # received in the window
    publishers: int    # amrd sessions that declared a publisher on it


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
    async def connect(self) -> RobotClient:
        """Open the session; ``NotConnected`` at once when nothing listens at the endpoint."""
        if self._bus is None:
            # zenoh.open may wait on a TCP connect to a remote host: keep it off the loop.
            self._bus = await asyncio.to_thread(Bus.client, self.endpoint, robot_id=self.robot_id,
                                                key_prefix=self.key_prefix, query_timeout_s=self.timeout,
                                                cert_file=self.tls_files["cert_file"], key_file=self.tls_files["key_file"],
                                                ca_file=self.tls_files["ca_file"])
        return self

    async def close(self) -> None:
        if self._bus is not None:
            bus, self._bus = self._bus, None
            self._pose_sub = None
            bus.close()

    async def __aenter__(self) -> RobotClient:
        return await self.connect()

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    @property
    def bus(self) -> Bus:
        if self._bus is None:
            raise NotConnected(f"not connected to {self.endpoint}: call 'await client.connect()' (or use 'async with')")
        return self._bus

    # --- requests -------------------------------------------------------------------------
    async def request(self, topic: str, request: Message | dict[str, Any] | None = None, timeout: float | None = None,
                      refused: type[RequestFailed] = RequestFailed) -> dict[str, Any]:
        """Ask ``topic`` with ``request`` (a message of ``amrd.messages.queries``, or a plain map);
        the reply map, or ``refused`` on ``ok: false``."""
        reply = await self.bus.query(topic, request if request is not None else {}, timeout=timeout or self.timeout)
        if reply.get("ok") is not True:
            raise refused(topic, reply)
        return reply

    async def _ask(self, topic: str, request: Message, reply_type: type[R], timeout: float | None = None,
                   refused: type[RequestFailed] = RequestFailed) -> R:
        """``request`` the typed way: the reply decoded as ``reply_type`` (``BusError`` naming
        the field when the daemon's reply does not fit it)."""
        reply = await self.request(topic, request, timeout, refused)
        try:
            return reply_type.from_wire(reply)
        except DecodeError as exc:
            raise BusError(f"{topic}: the reply is malformed: {exc}") from None

    async def set_goal(self, x: float, y: float, theta: float | None = None, *, timeout: float | None = None) -> q.GoalReply:
        """Send a goal in the map frame; the reply (goal id, path length, ...) or ``GoalRefused``."""
        req = q.GoalRequest(op="set", x=_finite("x", x), y=_finite("y", y), theta=None if theta is None else _finite("theta", theta))
        # the reply comes once the first path is planned: allow for a busy planner
        return await self._ask("goal", req, q.GoalReply, timeout or max(self.timeout, 10.0), GoalRefused)

    async def navigate(self, x: float, y: float, theta: float | None = None, *, timeout: float | None = None,
                       on_feedback: Callable[[NavFeedback], None] | None = None) -> NavStatus:
        """Send a goal and wait until it ends: the final ``NavStatus`` (state ``succeeded``), or
        ``GoalFailed`` (failed / cancelled, with the reason), ``GoalRefused`` (never accepted),
        ``BusTimeout`` after ``timeout`` s (the goal keeps going: cancel it if that is wanted).
        ``on_feedback`` gets every ``NavFeedback`` of the goal meanwhile."""
        status_sub = self.bus.subscribe("nav/status", NavStatus, maxsize=256)
        feedback_sub = self.bus.subscribe("nav/feedback", NavFeedback, maxsize=16) if on_feedback is not None else None
        try:
            reply = await self.set_goal(x, y, theta)
            goal_id = int(reply.goal_id or 0)
            try:
                async with asyncio.timeout(timeout):
                    final = await self._until_final(goal_id, status_sub, feedback_sub, on_feedback)
            except TimeoutError:
                raise BusTimeout(f"goal {goal_id} did not end within {timeout:g} s") from None
        finally:
            status_sub.close()
            if feedback_sub is not None:
                feedback_sub.close()
        if final.state != "succeeded":
            raise GoalFailed(final)
        return final

    async def _until_final(self, goal_id: int, status_sub: Subscription[NavStatus], feedback_sub, on_feedback) -> NavStatus:
        last_heard = time.monotonic()
        while True:
            if feedback_sub is not None and on_feedback is not None:
                while feedback_sub.pending():
                    fb = await feedback_sub.get()
                    if fb.goal_id == goal_id:
                        on_feedback(fb)
            try:
                st = await status_sub.get(timeout=0.25)
            except TimeoutError:
                st = None
            except BusClosed:
                raise BusError("the client was closed while waiting for the goal") from None
            if st is not None:
                last_heard = time.monotonic()
                if st.goal_id == goal_id and st.final:
                    return st
                continue
            if time.monotonic() - last_heard > 5.0:
                # nothing on nav/status for a while (a lost sample, a reconnect): ask
                last_heard = time.monotonic()
                s = await self.goal_status()
                if s.goal_id == goal_id and s.state in NavStatus.FINAL:
                    return NavStatus(stamp=0.0, goal_id=goal_id, state=s.state, reason=s.reason or "", detail=s.detail or "",
                                     elapsed_s=s.elapsed_s or 0.0, replans=s.replans or 0,
                                     distance_left_m=s.distance_left_m if s.distance_left_m is not None and math.isfinite(s.distance_left_m) else 0.0)
                if s.goal_id is not None and s.goal_id > goal_id:
                    return NavStatus(stamp=0.0, goal_id=goal_id, state="cancelled", reason="preempted",
                                     detail=f"goal {s.goal_id} replaced it")

    async def feedback(self, goal_id: int | None = None) -> AsyncIterator[NavFeedback]:
        """``NavFeedback`` of ``goal_id`` (default: whichever goal is active) until it ends."""
        sub = self.bus.subscribe("nav/feedback", NavFeedback, maxsize=16)
        try:
            while True:
                try:
                    fb = await sub.get()
                except BusClosed:
                    return
                if goal_id is not None and fb.goal_id != goal_id:
                    continue
                yield fb
                if fb.state in NavStatus.FINAL:
                    return
        finally:
            sub.close()

    async def cancel_goal(self, *, timeout: float | None = None) -> q.GoalReply:
        return await self._ask("goal", q.GoalRequest(op="cancel"), q.GoalReply, timeout, GoalRefused)

    async def goal_status(self, *, timeout: float | None = None) -> q.GoalReply:
        return await self._ask("goal", q.GoalRequest(op="status"), q.GoalReply, timeout)

    async def status(self, service: str | None = None, *, timeout: float | None = None) -> q.StatusReply:
        """The daemon's ``status``: every service's state, restarts, last error and counters."""
        return await self._ask("status", q.StatusRequest(service=service or None), q.StatusReply, timeout)

    async def save_map(self, name: str, *, timeout: float | None = None) -> q.MapSaveReply:
        """Ask the scan matcher (mapping mode) to write NAME.pgm/NAME.yaml."""
        if not isinstance(name, str):
            raise ValueError(f"a map name is a string, got {name!r}")
        return await self._ask("map/save", q.MapSaveRequest(name=name), q.MapSaveReply, timeout or max(self.timeout, 10.0))

    async def call(self, service: str, request: dict[str, Any] | None = None, *, timeout: float | None = None) -> dict[str, Any]:
        """Any queryable (``ros2 service call``): the reply, ``RequestFailed`` on ``ok: false``,
        ``BusError`` naming the services that do answer when nobody serves ``service``."""
        if request is not None and not isinstance(request, dict):
            raise ValueError(f"a request is a JSON object (a dict), got {type(request).__name__}")
        try:
            return await self.request(service, request, timeout)
        except RequestFailed:
            raise
        except BusError as exc:
            if not str(exc).startswith("nobody serves"):
                raise
            known = sorted(await self.services())
            raise BusError(f"{exc}; services: {', '.join(known) or 'none (is the daemon running?)'}") from None

    async def set_initial_pose(self, x: float, y: float, theta: float, *, std_xy_m: float | None = None,
                               std_theta_rad: float | None = None, timeout: float | None = None) -> q.Done:
        """Tell AMCL where the robot is (RViz's "2D Pose Estimate"): particles around (x, y, theta);
        the standard deviations default to the daemon's ``amcl.initial_pose`` ones."""
        cov: tuple[float, ...] | None = None
        if std_xy_m is not None or std_theta_rad is not None:
            if std_xy_m is None or std_theta_rad is None:
                raise ValueError("std_xy_m and std_theta_rad go together (the covariance's diagonal)")
            sxy, sth = _finite("std_xy_m", std_xy_m), _finite("std_theta_rad", std_theta_rad)
            if sxy <= 0 or sth <= 0:
                raise ValueError(f"standard deviations must be > 0, got {std_xy_m!r} m and {std_theta_rad!r} rad")
            cov = (sxy * sxy, 0.0, 0.0, 0.0, sxy * sxy, 0.0, 0.0, 0.0, sth * sth)
        req = q.InitialPoseRequest(x=_finite("x", x), y=_finite("y", y), theta=_finite("theta", theta), cov=cov)
        return await self._ask("amcl/initial_pose", req, q.Done, timeout)

    async def global_localization(self, *, timeout: float | None = None) -> q.Done:
        """Scatter AMCL's particles over the whole free map (the robot does not know where it is)."""
        return await self._ask("amcl/global_localization", q.GlobalLocalizationRequest(), q.Done, timeout)

    async def list_maps(self, *, timeout: float | None = None) -> q.MapListReply:
        """``current`` and ``maps`` (rows ``{"name", "file"}``): the maps ``load_map`` accepts by name."""
        return await self._ask("map/list", q.MapListRequest(), q.MapListReply, timeout)

    async def load_map(self, name: str, *, timeout: float | None = None) -> q.MapLoadReply:
        """Switch the robot's map to one of ``list_maps`` (by name: the daemon refuses paths)."""
        if not isinstance(name, str):
            raise ValueError(f"a map name is a string (see list_maps), got {name!r}")
        return await self._ask("map/load", q.MapLoadRequest(name=name), q.MapLoadReply, timeout or max(self.timeout, 10.0))

    # --- discovery ------------------------------------------------------------------------
    async def services(self, pattern: str = "**") -> dict[str, int]:
        """Topics served by a queryable (``call`` targets): ``{topic: servers}``."""
        return {t: len(z) for t, z in (await self.bus.discover(SERVER_TOKEN, pattern, timeout=self.timeout)).items()}

    async def publishers(self, pattern: str = "**") -> dict[str, int]:
        """Topics that amrd sessions publish on: ``{topic: publisher sessions}``."""
        return {t: len(z) for t, z in (await self.bus.discover(PUBLISHER_TOKEN, pattern, timeout=self.timeout)).items()}

    async def topics(self, window_s: float = 2.0, pattern: str = "**") -> list[TopicInfo]:
        """Every topic seen in ``window_s`` or declared by a publisher: its type (the schema of
        the last message; "" if none came), measured rate and publisher count (amrd sessions
        that declared it; a plain zenoh program publishing raw is seen but counts 0)."""
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s!r}")
        from .messages import DecodeError, decode_any

        sub: Subscription[Any] = self.bus.subscribe(pattern, None, maxsize=100_000)
        seen: dict[str, list[Any]] = {}  # topic -> [count, first, last, schema]
        loop = asyncio.get_running_loop()
        t_end = loop.time() + window_s
        try:
            while (left := t_end - loop.time()) > 0:
                try:
                    topic, payload = await sub.get_item(timeout=left)
                except TimeoutError:
                    break
                now = loop.time()
                e = seen.setdefault(topic, [0, now, now, ""])
                e[0] += 1
                e[2] = now
                try:
                    e[3] = decode_any(payload)._schema
                except DecodeError:
                    e[3] = e[3] or "<malformed>"
        finally:
            sub.close()
        pubs = await self.publishers(pattern)
        out = []
        for topic in sorted(set(seen) | set(pubs)):
            n, first, last, schema = seen.get(topic, [0, 0.0, 0.0, ""])
            rate = (n - 1) / (last - first) if n >= 2 and last > first else (n / window_s if n else 0.0)
            out.append(TopicInfo(topic, schema, round(rate, 2), n, pubs.get(topic, 0)))
        return out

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
        except TimeoutError:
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


class RobotClientSync:
    """The same operations, blocking, for plain scripts and notebooks: a ``RobotClient`` on a
    private event loop in a background thread, so it also works where a loop already runs
    (Jupyter, where ``asyncio.run`` raises). Connects in the constructor::

        with RobotClientSync("tcp/127.0.0.1:7447") as robot:
            robot.set_goal(4.0, 3.2)
            for pose in robot.subscribe("pose", timeout=5.0):
                print(pose.x, pose.y)

    Each method is the ``RobotClient`` one of the same name and raises the same errors.
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, robot_id: str = "amr1", **kwargs: Any) -> None:
        self._client = RobotClient(endpoint, robot_id, **kwargs)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="amrd-client-loop", daemon=True)
        self._thread.start()
        try:
            self._run(self._client.connect())
        except BaseException:
            self._stop_loop()
            raise

    @property
    def client(self) -> RobotClient:
        """The asynchronous client underneath (its coroutines run on this object's loop only)."""
        return self._client

    def _run(self, coro: Any) -> Any:
        if self._loop.is_closed():
            coro.close()
            raise NotConnected("the client is closed")
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result()
        except BaseException:  # KeyboardInterrupt in a notebook: do not leave the call running
            fut.cancel()
            raise

    def _stop_loop(self) -> None:
        if not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
            self._loop.close()

    def close(self) -> None:
        if not self._loop.is_closed():
            try:
                self._run(self._client.close())
            finally:
                self._stop_loop()

    def __enter__(self) -> RobotClientSync:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # a notebook cell that forgot close() must not leak the session
        try:
            self.close()
        except Exception:
            pass

    def subscribe(self, topic: str, msg_type: type[Message] = Message, *, maxsize: int = 16,
                  timeout: float | None = None) -> Iterator[Message]:
        """Decoded messages on ``topic``; ``BusTimeout`` when none comes within ``timeout`` s
        (None: wait for ever). Breaking out of the loop closes the subscription."""

        async def make() -> Subscription[Any]:
            return self._client.bus.subscribe(topic, msg_type, maxsize=maxsize)

        async def take(sub: Subscription[Any]) -> Message:
            try:
                return await sub.get(timeout=timeout)
            except TimeoutError:
                raise BusTimeout(f"no message on {topic!r} within {timeout:g} s") from None

        sub = self._run(make())
        try:
            while True:
                try:
                    yield self._run(take(sub))
                except BusClosed:
                    return
        finally:
            if not self._loop.is_closed():
                self._loop.call_soon_threadsafe(sub.close)

    def send_keyboard(self, linear: int, angular: int) -> None:
        async def send() -> None:
            self._client.send_keyboard(linear, angular)

        self._run(send())


def _blocking(name: str) -> Any:
    method = getattr(RobotClient, name)

    @functools.wraps(method)
    def call(self: RobotClientSync, *args: Any, **kwargs: Any) -> Any:
        return self._run(method(self._client, *args, **kwargs))

    return call


# (navigate's on_feedback runs on the client's loop thread)
for _name in ("request", "call", "status", "set_goal", "navigate", "cancel_goal", "goal_status", "save_map", "pose",
              "set_initial_pose", "global_localization", "list_maps", "load_map", "services", "publishers", "topics"):
    setattr(RobotClientSync, _name, _blocking(_name))
del _name
