"""The zenoh layer: one session per process, typed publish/subscribe, queryables and queries.

Key expressions are ``<bus.key_prefix>/<robot_id>/<topic>``; services use relative topics
(``scan``, ``health/*``). Everything here is non-blocking for the event loop:

* Zenoh callbacks run on zenoh's own threads. A subscription decodes on that thread, appends to
  a bounded deque that drops the oldest entry (counting the drop) and, when a reader waits,
  completes that reader's future with ``loop.call_soon_threadsafe`` -- at most one pending
  wake-up per subscription, so a stalled loop cannot pile up an unbounded
  backlog of callbacks (an unbounded queue let latency climb to about a second under overload).
* Malformed payloads raise ``DecodeError`` on the zenoh thread; they are counted per topic,
  logged (rate limited) and skipped. Nothing a remote peer sends can raise into a service.
* Queryable handlers are coroutines run on the loop; the reply is sent when the ``Query`` is
  dropped, which we do explicitly in a ``finally`` so a crashing handler still answers.
* Queries are zenoh ``get``s whose replies are handed to an asyncio future.
* Puts to other sessions carry each topic's congestion control and priority (``bus.qos``): the
  latched maps and a goal's outcome block until the link has room, the streams drop; every put
  carries a source info (publisher id, sequence number per topic) and a subscription counts the
  gaps as ``lost`` (see ``_TopicStats``), so nothing a congested link drops goes unseen.
* Per-source rate limit (``bus.limits.source_rate_hz``, on by default for the teleop and wheel
  command topics): a typed subscription of the daemon on such a topic takes at most that many
  messages a second from each publisher (keyed by the sample's zenoh source id, which amrd's
  clients set; samples without one share one entry). What comes sooner is not dropped but held,
  newer replacing older, and delivered when the period ends: the last command of a burst (a
  teleop release, a zero velocity) always arrives, at most one period late, and a flood costs
  neither decoding nor the queue. Raw subscriptions (the recorder), tools and the daemon's own
  puts are not limited.

Zenoh facts that shape this module (measured on this kind of machine, see design.md): a session
that is not closed keeps a background thread alive and hangs the process at exit, so ``Bus`` is
a context manager and every owner closes it in ``finally``; a client-mode open fails at once
when nothing listens at the endpoint; opening a second listener on a port in use fails with
"Address already in use".
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import queue
import socket
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import msgpack
import structlog
import zenoh

from .bus_watch import SessionWatch
from .messages.base import DecodeError, Message
from .messages.queries import Refusal

if TYPE_CHECKING:  # pragma: no cover
    from .config import AmrdConfig

M = TypeVar("M", bound=Message)
#: An async handler: the request (a typed ``Message`` when the queryable declares its request
#: type, the raw map otherwise) -> its reply message (sent as ``to_wire()`` with ``ok: true``),
#: a ``Refusal`` (sent with ``ok: false``), or a plain reply map (tools and tests; a plain
#: ``ok: false`` map is sent as the ``Refusal`` it holds).
QueryHandler = Callable[[Any], Awaitable["Message | dict[str, Any]"]]

_log = structlog.get_logger("amrd.bus")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# Queries served concurrently per queryable; beyond this a request is answered "busy" from the
# zenoh thread instead of queueing tasks without bound on the loop.
MAX_INFLIGHT_QUERIES = 64
# Per-topic receive counters are kept for this many distinct topics, the rest share one entry.
MAX_TRACKED_TOPICS = 512
OTHER_TOPICS = "<other topics>"
# Per-source rate limits keep state for this many publishers per subscription; the rest (and
# samples that carry no source id) share one entry, so ever new source ids cannot grow it.
MAX_TRACKED_SOURCES = 64
SHARED_SOURCE = "<other sources>"
# Liveliness token kinds (see Bus.discover): who publishes and who serves each topic.
PUBLISHER_TOKEN = "@pub"
SERVER_TOKEN = "@srv"
# At most one decode-error log line per topic per this many seconds (a fuzzing peer must not
# flood the journal); the counters stay exact.
_DECODE_LOG_PERIOD_S = 5.0


_CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}
_PRIORITY = {"real_time": zenoh.Priority.REAL_TIME, "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
             "interactive_low": zenoh.Priority.INTERACTIVE_LOW, "data_high": zenoh.Priority.DATA_HIGH,
             "data": zenoh.Priority.DATA, "data_low": zenoh.Priority.DATA_LOW, "background": zenoh.Priority.BACKGROUND}


def free_tcp_port() -> int:
    """A loopback TCP port nobody listened on a moment ago (the kernel's pick for port 0): the
    endpoint of a bus that must not meet another run's (each experiment run's daemon, tests,
    benches)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class BusError(RuntimeError):
    """A bus operation failed (no answer, an error reply, a closed bus)."""


class BusTimeout(BusError, TimeoutError):
    """A query got no reply within its timeout."""


class NotConnected(BusError):
    """The session could not reach the endpoint it was told to connect to."""


class EndpointInUse(BusError):
    """A listen endpoint is already taken (typically: another daemon is running)."""


class BusClosed(BusError):
    """The subscription or bus was closed."""


def _zenoh_config(mode: str, listen: list[str], connect: list[str], multicast: bool,
                  bus_config: Any = None, prefix: str = "") -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    # A client never listens; peers and routers listen on the configured endpoints only.
    cfg.insert_json5("listen/endpoints", json.dumps([] if mode == "client" else list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    # Gossip would make peers learn each other's addresses through the hub; the daemon is the
    # hub and tools connect to it explicitly, so it is off (and keeps open() at milliseconds).
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # Zenoh maps the shared-memory pool (16 MB) and metadata segment (1.2 MB) of every local
    # session that sends it a message over 3 kB, and keeps both after that session has gone
    # (zenoh#2787): a client restarted in a loop would grow the daemon by 17 MB each time. The
    # bus's messages are small (a scan is 10 kB), so they go over the socket unless configured.
    cfg.insert_json5("transport/shared_memory/enabled", json.dumps(bool(bus_config is not None and bus_config.shared_memory)))
    # Zenoh's admin space stays off: reading it while declarations arrive deadlocks the routing
    # (zenoh#2619), so any session that may query it could wedge the daemon.
    cfg.insert_json5("adminspace/enabled", "false")
    if bus_config is not None:
        from .security.zenoh_config import access_control, tls_settings

        if bus_config.tls is not None:
            cfg.insert_json5("transport/link/tls", json.dumps(tls_settings(bus_config.tls, listens=mode != "client")))
        if bus_config.access.enabled and mode != "client":
            cfg.insert_json5("access_control", json.dumps(access_control(bus_config.access, prefix)))
        # how long a blocking put waits for a link that makes no progress before zenoh closes it
        cfg.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                         json.dumps(round(bus_config.block_wait_before_close_s * 1e6)))
        limits = bus_config.limits
        # Zenoh drops a larger message before reassembling it: the memory a peer can make us hold.
        cfg.insert_json5("transport/link/rx/max_message_size", json.dumps(limits.transport_max_bytes()))
        if limits.remote_rate_hz and mode != "client":
            # downsampling runs per remote session (per face), ingress only: a per-client rate limit
            rules = [{"key_expr": f"{prefix}/{t}", "freq": float(hz)} for t, hz in limits.remote_rate_hz.items()]
            cfg.insert_json5("downsampling", json.dumps([{"id": "remote-rates", "flows": ["ingress"],
                                                          "messages": ["put", "delete", "query"], "rules": rules}]))
    return cfg


def _strip_zenoh_location(text: str) -> str:
    """Zenoh errors end with ' at <rust source path>'; keep the human part."""
    return text.split(" at /", 1)[0].strip().rstrip(".!").replace("  ", " ")


def pack_request(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack_map(payload: bytes, what: str) -> dict[str, Any]:
    """Decode a msgpack map (a query request or reply); ``DecodeError`` on anything else."""
    if not payload:
        return {}
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:
        raise DecodeError(f"{what} is not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"{what} must be a msgpack map, got {type(obj).__name__}")
    if not all(isinstance(k, str) for k in obj):
        raise DecodeError(f"{what} keys must be strings")
    return obj


class _TopicStats:
    """Per-topic receive counters, shared by every subscription on that topic in this process.

    ``lost``: messages that never arrived, from the gaps in each source's sequence numbers (zenoh
    source info, which every amrd publisher sets towards other sessions): what a congested link
    dropped on the way (``bus.qos`` drop), counted once however many subscriptions see the topic.
    A sequence number at or below the last one (a repeat, a restarted publisher) is no gap."""

    __slots__ = ("received", "drops", "decode_errors", "last_error", "_last_log", "lost", "_last_sn")

    def __init__(self) -> None:
        self.received = 0
        self.drops = 0
        self.decode_errors = 0
        self.last_error = ""
        self._last_log = -1e9
        self.lost = 0
        self._last_sn: dict[tuple[str, int], int] = {}

    def note_sn(self, source: tuple[str, int], sn: int) -> int:
        """Account for sequence number ``sn`` of ``source`` (under the bus's stats lock): the
        messages missing before it."""
        last = self._last_sn.get(source)
        if last is None and len(self._last_sn) >= MAX_TRACKED_SOURCES:
            self._last_sn.clear()  # ever new sources: start again rather than grow
        self._last_sn[source] = sn
        gap = sn - last - 1 if last is not None and sn > last + 1 else 0
        self.lost += gap
        return gap

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "drops": self.drops, "decode_errors": self.decode_errors, "lost": self.lost,
                "last_error": self.last_error}


class _SourceSlot:
    """Rate-limit state of one publisher on one subscription."""

    __slots__ = ("last_s", "pending", "armed")

    def __init__(self) -> None:
        self.last_s = -1e18  # when its last message was taken (monotonic s)
        self.pending: tuple[str, _TopicStats, bytes] | None = None  # the newest held back
        self.armed = False  # a delivery of ``pending`` is scheduled on the loop


def _source_of(sample: zenoh.Sample) -> str:
    info = sample.source_info
    return SHARED_SOURCE if info is None else str(info.source_id.zid)


class Subscription(Generic[M]):
    """A subscription feeding a bounded queue that drops the oldest item.

    Items are decoded messages of ``msg_type`` (``Message`` accepts any registered schema), or
    raw ``bytes`` when ``msg_type`` is None. ``get``/``__anext__`` return the message alone;
    ``get_item``/``items()`` return ``(topic, message)`` with the relative topic of the sample
    (useful with wildcards such as ``health/*``).
    """

    def __init__(self, bus: Bus, topic: str, msg_type: type[M] | None, maxsize: int, owner: str,
                 origin: str = "any") -> None:
        if maxsize < 1:
            raise ValueError(f"subscription maxsize must be >= 1, got {maxsize}")
        self.bus = bus
        self.topic = topic
        self.key = bus.key(topic)
        self.msg_type = msg_type
        # The class's decode, looked up once (a classmethod is re-bound on every access).
        self._decode = None if msg_type is None else msg_type.decode
        self.maxsize = maxsize
        self.owner = owner
        self.received = 0
        self.drops = 0
        self.errors = 0
        self.last_error = ""
        self._queue: collections.deque[tuple[str, Any]] = collections.deque()
        self._lock = threading.Lock()
        self._latest: Any = None
        self._loop = asyncio.get_running_loop()
        # The future the one waiting reader awaits; taken (set to None) by whoever schedules its
        # completion, so a burst of samples schedules one loop callback, not one per sample.
        self._waiter: asyncio.Future[None] | None = None
        self._reading = False
        self._closed = False
        # Only a wildcard subscription needs each sample's key turned back into a topic.
        self._wildcard = any(c in topic for c in "*$?#")
        self._stats = None if self._wildcard else bus._stats_for(topic)
        self._max_bytes = 0 if self._wildcard else bus.max_bytes_for(topic)
        # Per-source rate limit: the daemon's typed subscriptions on concrete topics that
        # bus.limits.source_rate_hz names (a tool or a raw recording sees every message).
        hz = 0.0 if (self._wildcard or msg_type is None or origin == "local" or bus.mode == "client") else bus.source_rate_for(topic)
        self.source_period_s = 1.0 / hz if hz > 0 else 0.0
        self._own_source = bus.zid if hz > 0 else ""
        self._sources: dict[str, _SourceSlot] = {}
        self.coalesced = 0  # messages replaced by a newer one of the same source before delivery
        # "any", "local" (this session's own puts only) or "remote" (other sessions' only)
        self.origin = origin
        locality = {"any": zenoh.Locality.ANY, "local": zenoh.Locality.SESSION_LOCAL, "remote": zenoh.Locality.REMOTE}[origin]
        self._sub: zenoh.Subscriber[None] | None = bus._session.declare_subscriber(
            self.key, zenoh.handlers.Callback(self._on_sample, self._on_drop), allowed_origin=locality)

    # --- zenoh thread ---------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            if self._wildcard:
                topic = self.bus.relative(str(sample.key_expr))
                stats = self.bus._stats_for(topic)
            else:
                assert self._stats is not None  # set for every non-wildcard subscription
                topic, stats = self.topic, self._stats
            size = len(sample.payload)
            limit = self._max_bytes if not self._wildcard else self.bus.max_bytes_for(topic)
            if size > limit:  # before copying or decoding anything
                self._count_error(topic, stats, f"payload of {size} bytes exceeds the {limit}-byte limit of {topic!r} (bus.limits)")
                return
            info = sample.source_info
            if info is not None:
                self.bus._note_source(topic, stats, info)
            payload = sample.payload.to_bytes()
            if self.source_period_s > 0 and not self._admit(_source_of(sample), topic, stats, payload):
                return  # held back: delivered when its source's period ends
            self._deliver(topic, stats, payload)
        except RuntimeError:
            pass  # the loop is closed: the process is shutting down
        except Exception as exc:  # zenoh prints and swallows callback errors: count them instead
            self.bus._callback_errors += 1
            _log.error("bus_callback_failed", topic=self.topic, error=f"{type(exc).__name__}: {exc}")

    def _deliver(self, topic: str, stats: _TopicStats, payload: bytes) -> None:
        """Decode and queue one payload (on the zenoh thread, or on the loop for a held-back one)."""
        decode = self._decode
        if decode is None:
            item: Any = payload
        else:
            try:
                item = decode(payload)
            except DecodeError as exc:
                self._count_error(topic, stats, str(exc))
                return
        with self._lock:
            if self._closed:
                return
            self.received += 1
            stats.received += 1
            if len(self._queue) >= self.maxsize:
                self._queue.popleft()
                self.drops += 1
                stats.drops += 1
            self._queue.append((topic, item))
            self._latest = item
            w, self._waiter = self._waiter, None
        if w is not None:
            self._loop.call_soon_threadsafe(self._release, w)

    def _admit(self, source: str, topic: str, stats: _TopicStats, payload: bytes) -> bool:
        """True: deliver now. False: held as its source's newest, delivered at the period's end."""
        now = time.monotonic()
        if source == self._own_source:
            return True  # this process's own puts are not limited
        with self._lock:
            slot = self._sources.get(source)
            if slot is None:
                if len(self._sources) >= MAX_TRACKED_SOURCES:
                    self._forget_idle_sources(now)
                if len(self._sources) >= MAX_TRACKED_SOURCES:
                    source = SHARED_SOURCE
                slot = self._sources.setdefault(source, _SourceSlot())
            wait = slot.last_s + self.source_period_s - now
            if wait <= 0 and slot.pending is None:
                slot.last_s = now
                return True
            if slot.pending is not None:
                self.coalesced += 1
            slot.pending = (topic, stats, payload)
            if slot.armed:
                return False
            slot.armed = True
        self._loop.call_soon_threadsafe(self._loop.call_later, max(wait, 0.0), self._release_held, source)
        return False

    def _forget_idle_sources(self, now: float) -> None:
        idle = [k for k, v in self._sources.items() if v.pending is None and now - v.last_s > self.source_period_s]
        for k in idle:
            del self._sources[k]

    # --- loop thread (held-back messages) ---------------------------------------------------
    def _release_held(self, source: str) -> None:
        with self._lock:
            slot = self._sources.get(source)
            if slot is None:
                return
            held, slot.pending, slot.armed = slot.pending, None, False
            if held is not None:
                slot.last_s = time.monotonic()
        if held is not None:
            self._deliver(*held)

    def _count_error(self, topic: str, stats: _TopicStats, text: str) -> None:
        with self._lock:
            self.errors += 1
            self.last_error = text
            stats.decode_errors += 1
            stats.last_error = text
            now = time.monotonic()
            log_it = now - stats._last_log >= _DECODE_LOG_PERIOD_S
            if log_it:
                stats._last_log = now
        if log_it:
            _log.warning("bus_payload_dropped", topic=topic, owner=self.owner, error=text, decode_errors=stats.decode_errors)

    def _on_drop(self) -> None:
        # Zenoh dropped the subscriber (undeclared or the session closed): end the iterator.
        try:
            self._loop.call_soon_threadsafe(self._mark_closed)
        except RuntimeError:
            pass

    # --- loop thread ----------------------------------------------------------------------
    def _release(self, waiter: asyncio.Future[None]) -> None:
        if not waiter.done():  # a reader that timed out or was cancelled has moved on
            waiter.set_result(None)

    def _wake(self) -> None:
        """Wake a waiting reader so it looks at the queue and the closed flag again."""
        with self._lock:
            w, self._waiter = self._waiter, None
        if w is not None:
            self._release(w)

    def _mark_closed(self) -> None:
        self._closed = True
        self._wake()

    def latest(self) -> M | None:
        """The newest message received (consumed or not), or None; never blocks."""
        return self._latest

    def pending(self) -> int:
        return len(self._queue)

    async def get_item(self, timeout: float | None = None) -> tuple[str, M]:
        """Next ``(topic, message)``; ``asyncio.TimeoutError`` after ``timeout`` s, ``BusClosed`` once closed and drained."""
        deadline = None if timeout is None else self._loop.time() + timeout
        while True:
            with self._lock:
                if self._queue:
                    return self._queue.popleft()
                closed = self._closed
                if not closed:
                    if self._reading:
                        raise BusError(f"subscription to {self.topic!r} already has a reader waiting")
                    waiter = self._waiter = self._loop.create_future()
                    self._reading = True
            if closed:
                raise BusClosed(f"subscription to {self.topic!r} is closed")
            try:
                if deadline is None:
                    await waiter
                else:
                    remaining = deadline - self._loop.time()
                    if remaining <= 0:
                        raise TimeoutError(f"no message on {self.topic!r} within {timeout} s")
                    # asyncio.timeout, not wait_for: on Python 3.11 wait_for swallows a
                    # cancellation that arrives together with a message (CPython gh-86296), and
                    # the service then ignores its stop until the supervisor's timeout.
                    try:
                        async with asyncio.timeout(remaining):
                            await waiter
                    except TimeoutError:
                        raise TimeoutError(f"no message on {self.topic!r} within {timeout} s") from None
            finally:
                with self._lock:
                    self._reading = False
                    if self._waiter is waiter:
                        self._waiter = None

    async def get(self, timeout: float | None = None) -> M:
        """Next message; ``asyncio.TimeoutError`` after ``timeout`` s."""
        return (await self.get_item(timeout))[1]

    def __aiter__(self) -> Subscription[M]:
        return self

    async def __anext__(self) -> M:
        try:
            return (await self.get_item())[1]
        except BusClosed:
            raise StopAsyncIteration from None

    async def items(self) -> AsyncIterator[tuple[str, M]]:
        while True:
            try:
                yield await self.get_item()
            except BusClosed:
                return

    def stats(self) -> dict[str, Any]:
        return {"topic": self.topic, "key": self.key, "owner": self.owner, "received": self.received,
                "drops": self.drops, "decode_errors": self.errors, "pending": len(self._queue),
                "lost": self._stats.lost if self._stats is not None else None,
                "decodes": self.msg_type is not None, "origin": self.origin,
                **({"per_source_hz": round(1.0 / self.source_period_s, 3), "coalesced": self.coalesced,
                    "sources": len(self._sources)} if self.source_period_s > 0 else {})}

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        if self._sub is None:
            return
        sub, self._sub = self._sub, None
        with self._lock:
            self._closed = True
        try:
            sub.undeclare()
        except Exception:  # the session may already be closed
            pass
        self.bus._forget(self)
        if not self._loop.is_closed():  # wake a reader so it sees the end
            self._loop.call_soon_threadsafe(self._wake)


class Queryable:
    """A queryable whose async handler runs on the event loop."""

    def __init__(self, bus: Bus, topic: str, handler: QueryHandler, owner: str,
                 request: type[Message] | None = None) -> None:
        if not asyncio.iscoroutinefunction(handler):
            raise TypeError(f"queryable {topic!r}: handler must be an async function (request dict -> reply dict)")
        self.bus = bus
        self.topic = topic
        self.key = bus.key(topic)
        self.handler = handler
        self.owner = owner
        self.request_type = request
        self.served = 0
        self.bad_requests = 0
        self.handler_errors = 0
        self._inflight = 0
        self._lock = threading.Lock()
        self._tasks: set[asyncio.Task[None]] = set()
        self._loop = asyncio.get_running_loop()
        # Reply on the concrete key (a wildcard query would otherwise get every reply under its
        # own wildcard key, and zenoh's consolidation would keep only one of them).
        self._concrete = not any(c in self.key for c in "*$?#")
        self._q: zenoh.Queryable[None] | None = bus._session.declare_queryable(self.key, zenoh.handlers.Callback(self._on_query))
        self._token = bus._declare_token(SERVER_TOKEN, topic)

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            busy = self._inflight >= MAX_INFLIGHT_QUERIES
            if not busy:
                self._inflight += 1
        if busy:
            self._reply_now(query, Refusal(error=f"{self.topic}: too many requests in flight, retry", reason="busy"))
            return
        try:
            self._loop.call_soon_threadsafe(self._spawn, query)
        except RuntimeError:  # loop closed: answer from here so the caller is not left waiting
            self._reply_now(query, Refusal(error=f"{self.topic}: daemon is shutting down", reason="shutting_down"))

    def _reply_key(self, query: zenoh.Query) -> Any:
        return self.key if self._concrete else query.key_expr

    def _reply_now(self, query: zenoh.Query, refusal: Refusal) -> None:
        try:
            query.reply(self._reply_key(query), pack_request(refusal.to_reply()))
        finally:
            query.drop()

    def _spawn(self, query: zenoh.Query) -> None:
        task = self._loop.create_task(self._serve(query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, query: zenoh.Query) -> None:
        reply: dict[str, Any] = Refusal(error=f"{self.topic}: internal error", reason="internal_error").to_reply()
        try:
            payload = query.payload
            size = len(payload) if payload is not None else 0
            limit = self.bus.max_request_bytes
            try:
                if size > limit:
                    raise DecodeError(f"request to {self.topic!r} of {size} bytes exceeds the {limit}-byte limit (bus.limits.max_request_bytes)")
                request: Any = unpack_map(payload.to_bytes() if payload is not None else b"", f"request to {self.topic!r}")
                if self.request_type is not None:
                    request = self.request_type.from_wire(request)
            except DecodeError as exc:
                self.bad_requests += 1
                reply = Refusal(error=f"{self.topic}: {exc}", reason=exc.reason, field=exc.field).to_reply()
            else:
                try:
                    reply = _reply_map(await self.handler(request))
                except asyncio.CancelledError:
                    reply = self._stopped()
                    raise
                except Exception as exc:
                    self.handler_errors += 1
                    _log.exception("bus_query_handler_failed", topic=self.topic, owner=self.owner)
                    reply = Refusal(error=f"{self.topic}: internal error: {type(exc).__name__}: {exc}",
                                    reason="internal_error").to_reply()
            self.served += 1
        except asyncio.CancelledError:
            reply = self._stopped()
            raise
        finally:
            with self._lock:
                self._inflight -= 1
            try:
                try:
                    data = pack_request(reply)
                except Exception as exc:
                    data = pack_request(Refusal(error=f"{self.topic}: reply not serialisable: {exc}", reason="internal_error").to_reply())
                query.reply(self._reply_key(query), data)
            except Exception as exc:
                _log.warning("bus_reply_failed", topic=self.topic, error=str(exc))
            finally:
                query.drop()

    def _stopped(self) -> dict[str, Any]:
        return Refusal(error=f"{self.topic}: service stopped while handling the request", reason="stopped").to_reply()

    def close(self) -> None:
        if self._q is None:
            return
        q, self._q = self._q, None
        for entity in (q, self._token):
            try:
                if entity is not None:
                    entity.undeclare()
            except Exception:
                pass
        for t in list(self._tasks):
            t.cancel()
        self.bus._forget(self)


def _reply_map(answer: Any) -> dict[str, Any]:
    """The wire map of what a handler returned: a reply message with ``ok: true``, a ``Refusal``
    with ``ok: false``; a plain map as it is, unless it is a refusal (then the ``Refusal`` it holds)."""
    if isinstance(answer, Refusal):
        return answer.to_reply()
    if isinstance(answer, Message):
        return {**answer.to_wire(), "ok": True}
    if not isinstance(answer, dict):
        raise TypeError(f"handler returned {type(answer).__name__}, not a reply message or a dict")
    if answer.get("ok", True) is not True:
        return Refusal.of(answer).to_reply()
    return {**answer, "ok": True}


class RemoteBatcher:
    """The daemon's messages to other sessions, sent together: each ``add`` is held and all held
    ones are put back to back ``period_s`` after the first of them (a timer on the publishing
    thread's event loop; at once from a thread without one, and when the bus closes). Zenoh's
    transmit thread wakes for each message it is handed while it is idle, and each wake-up and
    socket write cost the publishing process far more than the message's bytes (one remote
    subscriber of 16 messages spread over a 15 Hz scan period cost the publisher 1.3-2.2 ms of
    CPU a period, the same handed over back to back 0.4 ms: docs/architecture.md, Recording); put
    back to back they share a batch. Each topic has its own zenoh publisher towards other
    sessions only (``allowed_destination=REMOTE``), and its matching listener (a zenoh channel,
    read without blocking) says whether any remote subscriber wants it, so a topic nobody outside
    subscribes costs one channel read a message. Order is kept (one FIFO); what other sessions
    get is unchanged but for the delay: every message, its key, its bytes, its source info. A
    message on one of ``flush_topics`` goes at once, with all that is held: the scan, whose
    arrival time a recording keeps and a replay reproduces (one flush a scan, the timer's for the
    20-50 Hz messages between scans).

    Every message goes with a source info (its publisher's id, a sequence number per topic), so a
    receiver counts what a congested link dropped (``_TopicStats.lost``). A topic that blocks
    (``bus.qos``: the latched maps, a goal's status and feedback) is put from a sender thread, one
    per priority, in order: such a put may wait for a slow link (a client that stopped reading:
    up to zenoh's wait_before_close, then the link is closed), and the event loop that runs every
    service must not wait with it; a thread per priority so that a map waiting behind a slow
    link does not hold a goal's status behind it."""

    def __init__(self, period_s: float, flush_topics: Iterable[str] = ()) -> None:
        self.period_s = period_s
        self.flush_topics = frozenset(flush_topics)
        self._sn: dict[str, int] = {}
        # the blocking topics' priorities (by name: zenoh's Priority is not hashable), their queues and threads
        self._bulk: dict[str, str] = {}
        self._bulk_queues: dict[str, queue.SimpleQueue[tuple[zenoh.Publisher, bytes, zenoh.SourceInfo] | None]] = {}
        self._bulk_threads: dict[str, threading.Thread] = {}
        self.bulk_sent = 0
        self.bulk_failed = 0
        self._timer: asyncio.TimerHandle | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._listeners: dict[str, Any] = {}
        self._matched: set[str] = set()
        self._pending: collections.deque[tuple[str, bytes, zenoh.SourceInfo | None]] = collections.deque()
        self._armed = False
        self._closed = False
        self.sent = 0       # messages handed to zenoh for other sessions
        self.batches = 0    # flushes that sent any

    def declare(self, topic: str, pub: zenoh.Publisher, *, blocking_priority: zenoh.Priority | None = None) -> None:
        """``pub``: the topic's publisher towards other sessions; ``blocking_priority``: its
        priority when its puts block on a congested link (they go from that priority's sender
        thread)."""
        self._pubs[topic] = pub
        if blocking_priority is not None:
            self._bulk[topic] = str(blocking_priority).rsplit(".", 1)[-1].lower()
        try:
            self._listeners[topic] = pub.declare_matching_listener()
            status: Any = pub.matching_status  # a MatchingStatus (zenoh's stub says bool)
            if status.matching:
                self._matched.add(topic)
        except Exception as exc:  # no listener: always send this topic (correct, a little dearer)
            _log.warning("matching_listener_failed", topic=topic, error=str(exc))
            self._matched.add(topic)

    def _refresh(self, topic: str) -> bool:
        """Whether a remote subscriber wants ``topic``, after the listener's news (non-blocking)."""
        listener = self._listeners.get(topic)
        if listener is not None:
            while (status := listener.try_recv()) is not None:
                if status.matching:
                    self._matched.add(topic)
                else:
                    self._matched.discard(topic)
        return topic in self._matched

    def add(self, topic: str, payload: bytes, source: zenoh.SourceInfo | None) -> None:
        if self._closed or (topic not in self._matched and not self._refresh(topic)):
            return
        self._pending.append((topic, payload, source))
        if topic in self.flush_topics or self.period_s <= 0:
            self.flush()
            return
        if self._armed:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # a thread without an event loop (tools, tests): no one to flush later
            self.flush()
            return
        self._armed = True
        self._timer = loop.call_later(self.period_s, self.flush)

    def flush(self) -> None:
        self._armed = False
        if self._timer is not None:
            self._timer.cancel()  # flushed before its time (a flush topic, close): not again for nothing
            self._timer = None
        n = 0
        seen: set[str] = set()
        while self._pending:
            topic, payload, source = self._pending.popleft()
            pub = self._pubs.get(topic)
            if pub is None:
                continue
            if source is None:
                sn = self._sn[topic] = (self._sn.get(topic, 0) + 1) & 0xFFFFFFFF
                source = zenoh.SourceInfo(pub.id, sn)
            prio = self._bulk.get(topic)
            if prio is not None:
                self._send_bulk(prio, pub, payload, source)
                n += 1
                seen.add(topic)
                continue
            try:
                pub.put(payload, source_info=source)
                n += 1
            except Exception as exc:  # an undeclared publisher (closing): the rest still go
                _log.debug("remote_batch_put_failed", topic=topic, error=str(exc))
            seen.add(topic)
        for topic in seen:  # a subscriber gone meanwhile: stop holding that topic's messages
            self._refresh(topic)
        if n:
            self.sent += n
            self.batches += 1

    def _send_bulk(self, prio: str, pub: zenoh.Publisher, payload: bytes, source: zenoh.SourceInfo) -> None:
        q = self._bulk_queues.get(prio)
        if q is None:
            q = self._bulk_queues[prio] = queue.SimpleQueue()
            t = self._bulk_threads[prio] = threading.Thread(target=self._bulk_sender, args=(q,), daemon=True,
                                                            name=f"amrd-bus-block-{prio}")
            t.start()
        q.put((pub, payload, source))

    def _bulk_sender(self, q: queue.SimpleQueue) -> None:
        while (item := q.get()) is not None:
            pub, payload, source = item
            try:
                pub.put(payload, source_info=source)  # blocks while the link's queue is full
                self.bulk_sent += 1
            except Exception as exc:  # an undeclared publisher (closing), a link closed by zenoh
                self.bulk_failed += 1
                _log.warning("remote_bulk_put_failed", key=str(pub.key_expr), bytes=len(payload), error=str(exc))

    def stats(self) -> dict[str, Any]:
        return {"period_s": self.period_s, "sent": self.sent, "batches": self.batches,
                "remote_topics": len(self._matched), "bulk_sent": self.bulk_sent, "bulk_failed": self.bulk_failed,
                "bulk_pending": sum(q.qsize() for q in self._bulk_queues.values())}

    def close(self) -> None:
        self.flush()
        self._closed = True
        # what is queued goes out first, within zenoh's own bound on a blocked put
        # (block/wait_before_close, 5 s), after which it closes the link
        for q in self._bulk_queues.values():
            q.put(None)
        for t in self._bulk_threads.values():
            t.join(timeout=6.0)
        for obj in [*self._listeners.values(), *self._pubs.values()]:
            with contextlib.suppress(Exception):
                obj.undeclare()
        self._listeners.clear()
        self._pubs.clear()


class Bus:
    """One zenoh session per process. See docs/architecture.md for the API contract."""

    def __init__(self, config: AmrdConfig) -> None:
        bc = config.bus
        self.config = config
        self.prefix = f"{bc.key_prefix}/{config.robot_id}"
        self.mode = bc.mode
        self.listen = list(bc.listen) if bc.mode != "client" else []
        self.connect = list(bc.connect)
        self.default_queue_size = bc.queue_size
        self.default_query_timeout_s = bc.query_timeout_s
        self._limits = bc.limits
        self.max_request_bytes = bc.limits.max_request_bytes
        self._limit_cache: dict[str, int] = {}
        self._limit_patterns = [(zenoh.KeyExpr(f"{self.prefix}/{t}"), n) for t, n in bc.limits.topic_max_bytes.items()]
        self._source_rate_patterns = [(zenoh.KeyExpr(f"{self.prefix}/{t}"), hz) for t, hz in bc.limits.source_rate_hz.items()]
        self._qos_patterns = [(zenoh.KeyExpr(f"{self.prefix}/{t}"), _CONGESTION[q.congestion], _PRIORITY[q.priority])
                              for t, q in bc.qos.items()]
        self._qos_cache: dict[str, tuple[zenoh.CongestionControl, zenoh.Priority]] = {}
        # A replay's or a test's every put waits for the link rather than be dropped (Bus.client(block=True)).
        self.block_all = False
        # A client names itself on every put (zenoh source info: its publisher id and a sequence
        # number), so the daemon's per-source rate limit tells clients apart; the daemon names
        # itself only on the rate-limited topics (its own puts there are never limited).
        self._tagged: set[str] = set()
        self._source_sn: dict[str, int] = {}
        self._publishers: dict[str, zenoh.Publisher | zenoh.KeyExpr] = {}
        # The daemon's messages to other sessions go out together (RemoteBatcher); its own
        # services get them at once through the local publishers.
        # a peer's puts to other sessions always go through the batcher, at period 0 each at once:
        # its topics that block wait in a sender thread, never on the event loop
        self._remote_batch: RemoteBatcher | None = (RemoteBatcher(bc.remote_batch_period_s, bc.remote_batch_flush_topics)
                                                    if bc.mode != "client" else None)
        self._subscriptions: list[Subscription[Any]] = []
        self._queryables: list[Queryable] = []
        self._stats: dict[str, _TopicStats] = {}
        self._stats_lock = threading.Lock()
        self._callback_errors = 0
        self.published = 0
        self._tokens: list[Any] = []
        self._closed = False
        try:
            self._session = zenoh.open(_zenoh_config(bc.mode, self.listen, self.connect, bc.multicast_scouting,
                                                     bc, self.prefix))
        except zenoh.ZError as exc:
            raise self._open_error(str(exc)) from None
        self._source_id = self._session.id  # a client's puts name the session as their source
        self.session_watch: SessionWatch | None = None
        if bc.mode != "client" and bc.limits.max_declarations_per_session:
            self.session_watch = SessionWatch(self._session, self.prefix, bc.limits.max_declarations_per_session,
                                              bc.limits.refused_session_ban_s)

    def _open_error(self, text: str) -> BusError:
        human = _strip_zenoh_location(text)
        if "Address already in use" in text:
            which = next((e for e in self.listen if e.split("/", 1)[-1] in text), ", ".join(self.listen))
            return EndpointInUse(f"cannot listen on {which}: address already in use (is another amrd running?)")
        if "Unable to connect" in text and any(e.startswith("tls/") for e in self.connect):
            return NotConnected(f"cannot reach {', '.join(self.connect)}: {human} (is the daemon listening there, and "
                                "does it accept this certificate? A daemon with mtls refuses a client without one)")
        if "Unable to connect" in text:
            return NotConnected(f"cannot reach {', '.join(self.connect) or 'any endpoint'}: {human} (is the daemon running and listening there?)")
        return BusError(f"cannot open the zenoh session ({self.mode}): {human}")

    # --- construction helpers -------------------------------------------------------------
    @classmethod
    def client(cls, endpoint: str = DEFAULT_ENDPOINT, *, robot_id: str = "amr1", key_prefix: str = "amr",
               query_timeout_s: float = 2.0, cert_file: str | None = None,
               key_file: str | None = None, ca_file: str | None = None, block: bool = False) -> Bus:
        """A client-mode session connected to the daemon at ``endpoint`` (for tools and remote programs).

        A ``tls/`` endpoint needs ``ca_file`` (the CA that signed the daemon's certificate) and,
        when the daemon requires mutual TLS, this client's ``cert_file`` and ``key_file``.
        ``block``: every put waits for room on a congested link instead of being dropped, whatever
        ``bus.qos`` says (a replay: what was recorded is delivered, late rather than never).
        Raises ``ConfigError`` when the files are missing or do not fit together.
        """
        from .config import AmrdConfig, BusConfig, ConfigError
        from .config.base import ValidationError, format_validation_error
        from .config.security import TlsConfig

        if endpoint.startswith(("tls/", "quic/")) and not (ca_file or cert_file or key_file):
            raise ConfigError("client TLS", [f"{endpoint} needs this client's certificate: --cert FILE --key FILE --ca FILE "
                                             "(amrctl; cert_file/key_file/ca_file in Python), from amrd certs issue"])
        try:
            tls = None
            if ca_file or cert_file or key_file:
                if not (ca_file and cert_file and key_file):
                    raise ConfigError("client TLS", ["--ca, --cert and --key go together (the CA, this client's certificate and its key)"])
                tls = TlsConfig(root_ca_file=ca_file, cert_file=cert_file, key_file=key_file)
            cfg = AmrdConfig(robot_id=robot_id, services=[],
                             bus=BusConfig(mode="client", listen=[], connect=[endpoint], key_prefix=key_prefix,
                                           query_timeout_s=query_timeout_s, tls=tls))
        except ValidationError as exc:
            raise ConfigError("client TLS", format_validation_error(exc)) from None
        bus = cls(cfg)
        bus.block_all = block
        return bus

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- keys -----------------------------------------------------------------------------
    def key(self, topic: str) -> str:
        if not isinstance(topic, str) or not topic or topic.startswith("/") or topic.endswith("/") or "//" in topic:
            raise ValueError(f"bad topic {topic!r}: a relative key like 'scan' or 'health/*'")
        return f"{self.prefix}/{topic}"

    def relative(self, key: str) -> str:
        p = self.prefix + "/"
        return key[len(p):] if key.startswith(p) else key

    # --- publish --------------------------------------------------------------------------
    def publish(self, topic: str, msg: Message) -> None:
        """Encode and send ``msg`` on ``topic``. This session's subscribers get it at once; other
        sessions with the topic's ``bus.qos``: dropped on a congested link (counted by the
        receivers as lost) or, for the topics that block, waited for (a client waits here; the
        daemon's wait in the batcher's sender threads, not on the loop)."""
        if self._closed:
            raise BusClosed("the bus is closed")
        if not isinstance(msg, Message):
            raise TypeError(f"publish({topic!r}): expected a Message, got {type(msg).__name__}")
        # publish_bytes inlined (one frame fewer on the publisher's path, see bench_bus).
        pub = self._publishers.get(topic) or self._declare_publisher(topic)
        payload = msg.encode()
        if topic in self._tagged:
            self._put_tagged(topic, pub, payload)
        else:  # an untagged topic is one of the daemon's declared publishers (every client topic is tagged)
            pub.put(payload)  # type: ignore[union-attr]
            if self._remote_batch is not None:
                self._remote_batch.add(topic, payload, None)
        self.published += 1

    def publish_bytes(self, topic: str, payload: bytes) -> None:
        """Send raw bytes (tests and tools; services publish typed messages)."""
        self._check_open()
        pub = self._publishers.get(topic) or self._declare_publisher(topic)
        if topic in self._tagged:
            self._put_tagged(topic, pub, payload)
        else:
            pub.put(payload)  # type: ignore[union-attr]
            if self._remote_batch is not None:
                self._remote_batch.add(topic, payload, None)
        self.published += 1

    def flush_remote(self) -> None:
        """Send at once what is held for other sessions (``RemoteBatcher``): for a publisher whose
        pace is the point, such as a replay into a peer bus."""
        if self._remote_batch is not None:
            self._remote_batch.flush()

    def _put_tagged(self, topic: str, pub: zenoh.Publisher | zenoh.KeyExpr, payload: bytes) -> None:
        sn = self._source_sn[topic] = (self._source_sn.get(topic, 0) + 1) & 0xFFFFFFFF
        if isinstance(pub, zenoh.KeyExpr):  # a client's topic: put through the session (see _declare_publisher)
            cc, prio = self.qos_for(topic)
            self._session.put(pub, payload, source_info=zenoh.SourceInfo(self._source_id, sn), congestion_control=cc,
                              priority=prio)
        else:
            source = zenoh.SourceInfo(pub.id, sn)
            pub.put(payload, source_info=source)
            if self._remote_batch is not None:
                self._remote_batch.add(topic, payload, source)

    def _declare_publisher(self, topic: str) -> zenoh.Publisher | zenoh.KeyExpr:
        if any(c in topic for c in "*$?#"):
            raise ValueError(f"cannot publish on a wildcard topic {topic!r}")
        # A client puts through its session on the topic's key and declares no zenoh publisher:
        # the daemon (peer or router) keeps about 1 kB for good for every distinct key a remote
        # client declared a publisher on, after that client has closed cleanly too (zenoh 1.10.2;
        # a bare put or a liveliness token on the key leaves nothing), so a tool publishing on
        # ever new topics would grow the daemon without end. The daemon's own topics go through
        # declared publishers (local, and the fast path of every scan).
        # Towards other sessions each topic has the congestion control and priority bus.qos gives
        # it (the session-local publisher delivers in this thread: no queue to be congested).
        pub: zenoh.Publisher | zenoh.KeyExpr
        cc, prio = self.qos_for(topic)
        if self.mode == "client":
            pub = zenoh.KeyExpr(self.key(topic))
        elif self._remote_batch is not None:
            # two publishers: this session's subscribers at once, other sessions' in the batch
            pub = self._session.declare_publisher(self.key(topic), allowed_destination=zenoh.Locality.SESSION_LOCAL)
            self._remote_batch.declare(topic, self._session.declare_publisher(self.key(topic), congestion_control=cc, priority=prio,
                                                                              allowed_destination=zenoh.Locality.REMOTE),
                                       blocking_priority=prio if cc == zenoh.CongestionControl.BLOCK else None)
        else:
            pub = self._session.declare_publisher(self.key(topic), congestion_control=cc, priority=prio)
        self._publishers[topic] = pub
        if self.mode == "client" or self.source_rate_for(topic) > 0:
            self._tagged.add(topic)
        token = self._declare_token(PUBLISHER_TOKEN, topic)
        if token is not None:
            self._tokens.append(token)
        return pub

    # --- discovery ------------------------------------------------------------------------
    def _declare_token(self, kind: str, topic: str) -> Any:
        """A liveliness token ``<prefix>/<kind>/<session id>/<topic>`` for as long as this
        session publishes (or serves) ``topic``: zenoh withdraws it when the session goes away,
        so ``discover`` sees only live entities. ``@`` chunks are verbatim: no data key
        expression (``amr/amr1/**``) ever matches them."""
        try:
            return self._session.liveliness().declare_token(f"{self.prefix}/{kind}/{self.zid}/{topic}")
        except Exception as exc:  # discovery is a convenience; never let it break a publisher
            _log.warning("liveliness_token_failed", topic=topic, kind=kind, error=str(exc))
            return None

    @property
    def zid(self) -> str:
        """This session's zenoh id."""
        return str(self._session.info.zid())

    async def discover(self, kind: str, pattern: str = "**", timeout: float = 1.0) -> dict[str, set[str]]:
        """Live publishers (``PUBLISHER_TOKEN``) or servers (``SERVER_TOKEN``) of amrd buses on
        this prefix whose topic matches ``pattern``: ``{topic: {session ids}}``. Only amrd Bus
        sessions declare tokens; a plain zenoh program publishing on the prefix is not counted."""
        self._check_open()
        if kind not in (PUBLISHER_TOKEN, SERVER_TOKEN):
            raise ValueError(f"kind must be {PUBLISHER_TOKEN!r} or {SERVER_TOKEN!r}, got {kind!r}")
        self.key(pattern)  # the same topic checks as everywhere
        base = f"{self.prefix}/{kind}/"

        def get() -> dict[str, set[str]]:
            found: dict[str, set[str]] = {}
            for reply in self._session.liveliness().get(f"{base}*/{pattern}", timeout=timeout):
                if reply.ok is None:
                    continue
                rest = str(reply.ok.key_expr)[len(base):]
                zid, _, topic = rest.partition("/")
                if topic:
                    found.setdefault(topic, set()).add(zid)
            return found

        return await asyncio.to_thread(get)

    # --- subscribe ------------------------------------------------------------------------
    def subscribe(self, topic: str, msg_type: type[M] | None = Message, maxsize: int | None = None, *, owner: str = "",  # type: ignore[assignment]  # mypy#3737
                  local_only: bool = False, remote_only: bool = False) -> Subscription[M]:
        """Subscribe ``topic`` (wildcards allowed) into a bounded queue; must be called on the loop.

        ``local_only``: deliver only what this process's own session publishes (zenoh's
        ``allowed_origin=Locality.SESSION_LOCAL``): a remote peer's put is never delivered. The
        daemon's internal stages (``cmd/vel/nav``, ``cmd/vel/arbitrated``, ``cmd/vel/safe``) use
        it. ``remote_only``: the opposite, only other sessions' puts (``cmd/wheels`` from outside,
        which the daemon itself also publishes as what it wrote).
        """
        self._check_open()
        if msg_type is not None and not (isinstance(msg_type, type) and issubclass(msg_type, Message)):
            raise TypeError(f"subscribe({topic!r}): msg_type must be a Message class or None, got {msg_type!r}")
        if local_only and remote_only:
            raise ValueError(f"subscribe({topic!r}): local_only and remote_only exclude each other")
        origin = "local" if local_only else "remote" if remote_only else "any"
        sub: Subscription[M] = Subscription(self, topic, msg_type, maxsize or self.default_queue_size, owner, origin)
        self._subscriptions.append(sub)
        return sub

    def subscriptions(self) -> list[Subscription[Any]]:
        """Every open subscription of this process (the fuzz test iterates over them)."""
        return list(self._subscriptions)

    def subscription_stats(self) -> list[dict[str, Any]]:
        """Per open subscription: topic, key, owner, counters (``status`` lists them)."""
        return [s.stats() for s in self._subscriptions]

    def _stats_for(self, topic: str) -> _TopicStats:
        s = self._stats.get(topic)
        if s is None:
            with self._stats_lock:
                # A wildcard subscription must not let a remote peer grow this table without
                # bound by publishing on ever new keys: past the cap they share one entry.
                if topic not in self._stats and len(self._stats) >= MAX_TRACKED_TOPICS:
                    topic = OTHER_TOPICS
                s = self._stats.setdefault(topic, _TopicStats())
        return s

    def _note_source(self, topic: str, stats: _TopicStats, info: zenoh.SourceInfo) -> None:
        """A sample's source and sequence number (zenoh thread): a gap is counted as lost, and
        logged at most once per topic per _DECODE_LOG_PERIOD_S."""
        sid = info.source_id
        with self._stats_lock:
            gap = stats.note_sn((str(sid.zid), int(sid.eid)), int(info.source_sn))
            log_it = gap > 0 and time.monotonic() - stats._last_log >= _DECODE_LOG_PERIOD_S
            if log_it:
                stats._last_log = time.monotonic()
        if log_it:
            _log.warning("bus_messages_lost", topic=topic, missing=gap, lost=stats.lost,
                         note="dropped on the way by a congested link (bus.qos: drop)")

    def max_bytes_for(self, topic: str) -> int:
        """The payload limit of a concrete topic (``bus.limits``): its first matching pattern, else the default."""
        n = self._limit_cache.get(topic)
        if n is None:
            n = self._limits.max_message_bytes
            try:
                key = zenoh.KeyExpr(f"{self.prefix}/{topic}")
                for pattern, limit in self._limit_patterns:
                    if pattern.includes(key):
                        n = limit
                        break
            except Exception:  # not a key expression of ours: the default limit
                pass
            if len(self._limit_cache) < MAX_TRACKED_TOPICS:
                self._limit_cache[topic] = n
        return n

    def source_rate_for(self, topic: str) -> float:
        """Messages per second per source a daemon subscription takes on ``topic`` (0: no limit)."""
        try:
            key = zenoh.KeyExpr(f"{self.prefix}/{topic}")
        except Exception:
            return 0.0
        return next((float(hz) for pattern, hz in self._source_rate_patterns if pattern.includes(key)), 0.0)

    def qos_for(self, topic: str) -> tuple[zenoh.CongestionControl, zenoh.Priority]:
        """Congestion control and priority of ``topic``'s puts to other sessions (``bus.qos``:
        its first matching pattern, else drop at priority data); block for every topic when
        ``block_all``."""
        q = self._qos_cache.get(topic)
        if q is None:
            q = (zenoh.CongestionControl.DROP, zenoh.Priority.DATA)
            try:
                key = zenoh.KeyExpr(f"{self.prefix}/{topic}")
                q = next(((cc, prio) for pattern, cc, prio in self._qos_patterns if pattern.includes(key)), q)
            except Exception:  # not a key expression of ours: the default
                pass
            if len(self._qos_cache) < MAX_TRACKED_TOPICS:
                self._qos_cache[topic] = q
        return (zenoh.CongestionControl.BLOCK, q[1]) if self.block_all else q

    def topic_stats(self) -> dict[str, dict[str, Any]]:
        """Per received topic: received, drops, decode_errors, last_error."""
        with self._stats_lock:
            return {t: s.as_dict() for t, s in sorted(self._stats.items())}

    # --- queries --------------------------------------------------------------------------
    def declare_queryable(self, topic: str, handler: QueryHandler, *, request: type[Message] | None = None,
                          owner: str = "") -> Queryable:
        """Serve ``topic``: ``handler`` gets each request decoded as ``request`` (a message of
        ``amrd.messages.queries``; a malformed one is answered here, naming the field) or, with
        None, the raw map (tools and tests)."""
        self._check_open()
        q = Queryable(self, topic, handler, owner, request)
        self._queryables.append(q)
        return q

    def queryables(self) -> list[Queryable]:
        return list(self._queryables)

    def queryable_stats(self) -> list[dict[str, Any]]:
        return [{"topic": q.topic, "owner": q.owner, "served": q.served, "bad_requests": q.bad_requests,
                 "handler_errors": q.handler_errors} for q in self._queryables]

    async def query(self, topic: str, request: Message | dict[str, Any] | None = None, timeout: float | None = None) -> dict[str, Any]:
        """Send ``request`` (a request message, or a plain map) to the queryable on ``topic``;
        the first reply as a dict.

        Raises ``BusTimeout`` when nothing replied in time and ``BusError`` when nobody serves
        the topic or the reply is an error / not a map. An ``{"ok": false}`` reply is returned
        as is: whether that is an exception is the caller's business (see ``amrd.client``).
        """
        replies = await self.query_all(topic, request, timeout, first_only=True)
        return replies[0][1]

    async def query_all(self, topic: str, request: Message | dict[str, Any] | None = None, timeout: float | None = None,
                        *, first_only: bool = False) -> list[tuple[str, dict[str, Any]]]:
        """Every reply as ``(topic, dict)`` (wildcard queries); same errors as ``query``."""
        self._check_open()
        if isinstance(request, Message):
            request = request.to_wire()
        if request is not None and not isinstance(request, dict):
            raise TypeError(f"query({topic!r}): request must be a message or a dict, got {type(request).__name__}")
        timeout = self.default_query_timeout_s if timeout is None else float(timeout)
        if not timeout > 0:
            raise ValueError(f"query timeout must be > 0 s, got {timeout}")
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        replies: list[tuple[str, dict[str, Any]]] = []
        errors: list[str] = []

        def on_reply_loop(item: tuple[str, Any, str | None]) -> None:
            key, data, err = item
            if err is not None:
                errors.append(err)
                return
            try:
                replies.append((self.relative(key), unpack_map(data, f"reply from {key!r}")))
            except DecodeError as exc:
                errors.append(str(exc))
            if first_only and replies and not done.done():
                done.set_result(None)

        def on_reply(reply: zenoh.Reply) -> None:  # zenoh thread
            try:
                item: tuple[str, bytes, str | None]
                if reply.ok is not None:
                    item = (str(reply.ok.key_expr), reply.ok.payload.to_bytes(), None)
                else:
                    err = reply.err
                    item = ("", b"", err.payload.to_string() if err is not None else "error reply")
                loop.call_soon_threadsafe(on_reply_loop, item)
            except RuntimeError:
                pass

        def on_done() -> None:  # zenoh thread: every reply was delivered (or the timeout hit)
            try:
                loop.call_soon_threadsafe(lambda: None if done.done() else done.set_result(None))
            except RuntimeError:
                pass

        payload = pack_request(request or {})
        # query_all asks every matching queryable; query lets zenoh pick the best match.
        target = zenoh.QueryTarget.BEST_MATCHING if first_only else zenoh.QueryTarget.ALL
        self._session.get(self.key(topic), zenoh.handlers.Callback(on_reply, on_done), payload=payload,
                          timeout=timeout, target=target)
        try:
            # Zenoh enforces the timeout itself; the margin only guards against a lost callback.
            async with asyncio.timeout(timeout + 1.0):
                await asyncio.shield(done)
        except TimeoutError:
            pass
        # Replies queued by call_soon_threadsafe before ``done`` are already applied (FIFO).
        if replies:
            return replies
        if any(e.strip().lower() == "timeout" for e in errors) or not done.done():
            raise BusTimeout(f"no reply to {topic!r} within {timeout:g} s")
        if errors:
            raise BusError(f"{topic}: {errors[0]}")
        if any(e.startswith(("tls/", "quic/")) for e in self.connect):  # access control answers a denial with silence
            raise BusError(f"nobody serves {topic!r} on {self.prefix} to this client (is the daemon running that service, "
                           "and may this certificate's role ask it? see bus.access.roles)")
        raise BusError(f"nobody serves {topic!r} on {self.prefix} (is the daemon running that service?)")

    # --- health / lifecycle ---------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        return {"mode": self.mode, "prefix": self.prefix, "published": self.published,
                "subscriptions": len(self._subscriptions), "queryables": len(self._queryables),
                "callback_errors": self._callback_errors, "topics": self.topic_stats(),
                "sessions": self.session_watch.stats() if self.session_watch is not None else None,
                "remote_batch": self._remote_batch.stats() if self._remote_batch is not None else None}

    def _forget(self, obj: Any) -> None:
        for lst in (self._subscriptions, self._queryables):
            try:
                lst.remove(obj)
            except ValueError:
                pass

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosed("the bus is closed")

    @property
    def closed(self) -> bool:
        return self._closed

    def scoped(self, owner: str) -> BusScope:
        return BusScope(self, owner)

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent). A session left open hangs the process at exit."""
        if self._closed:
            return
        self._closed = True
        if self.session_watch is not None:
            self.session_watch.close()
        if self._remote_batch is not None:
            self._remote_batch.close()  # what is pending goes out first
        for q in list(self._queryables):
            q.close()
        for s in list(self._subscriptions):
            s.close()
        for p in self._publishers.values():
            try:
                if isinstance(p, zenoh.Publisher):
                    p.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        for t in self._tokens:
            try:
                t.undeclare()
            except Exception:
                pass
        self._tokens.clear()
        try:
            self._session.close()
        except Exception as exc:  # pragma: no cover - closing must never mask the original error
            _log.warning("bus_close_failed", error=str(exc))


class BusScope:
    """The bus as one service sees it: same API, but it remembers what the service declared so
    the supervisor can close it all when the service stops or crashes (a restarted service
    declares its subscriptions again) and attribute drop/decode counters to the service."""

    def __init__(self, bus: Bus, owner: str) -> None:
        self.bus = bus
        self.owner = owner
        self._subs: list[Subscription[Any]] = []
        self._queryables: list[Queryable] = []
        self._retired: dict[str, int] = {}  # counters of subscriptions closed by earlier runs

    def __getattr__(self, name: str) -> Any:
        # Everything not scoped (closed, prefix, topic_stats, publish_bytes, ...) is the bus's.
        return getattr(self.bus, name)

    # the Bus API ---------------------------------------------------------------------------
    def key(self, topic: str) -> str:
        return self.bus.key(topic)

    def relative(self, key: str) -> str:
        return self.bus.relative(key)

    def publish(self, topic: str, msg: Message) -> None:
        self.bus.publish(topic, msg)

    def publish_bytes(self, topic: str, payload: bytes) -> None:
        self.bus.publish_bytes(topic, payload)

    def subscribe(self, topic: str, msg_type: type[M] | None = Message, maxsize: int | None = None, *,  # type: ignore[assignment]  # mypy#3737
                  local_only: bool = False, remote_only: bool = False) -> Subscription[M]:
        sub = self.bus.subscribe(topic, msg_type, maxsize, owner=self.owner, local_only=local_only, remote_only=remote_only)
        self._subs.append(sub)
        return sub

    def declare_queryable(self, topic: str, handler: QueryHandler, *, request: type[Message] | None = None) -> Queryable:
        q = self.bus.declare_queryable(topic, handler, request=request, owner=self.owner)
        self._queryables.append(q)
        return q

    async def query(self, topic: str, request: Message | dict[str, Any] | None = None, timeout: float | None = None) -> dict[str, Any]:
        return await self.bus.query(topic, request, timeout)

    async def query_all(self, topic: str, request: Message | dict[str, Any] | None = None, timeout: float | None = None) -> list[tuple[str, dict[str, Any]]]:
        return await self.bus.query_all(topic, request, timeout)

    # supervision ---------------------------------------------------------------------------
    def subscriptions(self) -> list[Subscription[Any]]:
        return [s for s in self._subs if not s.closed]

    def counters(self) -> dict[str, int]:
        """Bus counters of this service's subscriptions, keyed ``bus.<topic>.<counter>``."""
        out: dict[str, int] = dict(self._retired)
        for s in self._subs:
            for name, value in (("received", s.received), ("drops", s.drops), ("decode_errors", s.errors)):
                k = f"bus.{s.topic}.{name}"
                out[k] = out.get(k, 0) + value
            if s._stats is not None:  # the process's count for the topic (one per topic, not per subscription)
                out[f"bus.{s.topic}.lost"] = s._stats.lost
        return out

    def close(self) -> None:
        """Undeclare everything this service declared (publishers are shared and stay)."""
        for q in self._queryables:
            q.close()
        for s in self._subs:
            s.close()
        # Counters are cumulative over restarts: fold the closed subscriptions into _retired.
        self._retired = self.counters()
        self._queryables.clear()
        self._subs.clear()
