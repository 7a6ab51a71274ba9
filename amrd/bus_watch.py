"""What a remote amrd session makes the daemon keep: its topics counted, a session over the
bound closed and kept out for a while.

Zenoh keeps state for every key a remote session uses (a put's key, a subscriber, queryable,
token): about 1.4 kB per key with amrd's ``Bus.client`` (the key's resource and the liveliness
token; it declares no zenoh publisher, whose state zenoh would keep for good after a session
ended without undeclaring it, see ``Bus._declare_publisher``), for as long as that session is
open, and has no setting that bounds how many a session may declare (``access_control`` does
not help: a refused key costs as much). Zenoh's admin space lists every declaration with the
sessions that made it, but
reading it while declarations arrive wedges zenoh's routing for good (its handlers reply while
holding the routing tables' read lock, and a declaration queued between the two reads blocks
both: zenoh#2619, reproduced here on zenoh 1.10.2), so the daemon counts what amrd's sessions
announce instead:

* every ``Bus`` session declares a liveliness token ``<prefix>/@pub/<zid>/<topic>`` per topic it
  publishes on and ``<prefix>/@srv/<zid>/<topic>`` per queryable (``Bus.discover``); the watch
  subscribes to them and counts each remote session's topics;
* a session with more than ``max_declarations_per_session`` is refused: logged
  (``bus_session_refused``: its zid, its count, its addresses), counted in the bus's health, its
  links closed (the link's TCP socket in this process is shut down, which makes zenoh close the
  transport and drop everything the session declared) and its zenoh id banned for
  ``refused_session_ban_s``, doubled at each new offence of the same id (up to a day);
* a banned session that reconnects (zenoh clients do, about once a second, and declare
  everything again) has its link shut down in zenoh's link event; what it re-declared
  meanwhile goes with the link.

What it does not see: a program using zenoh directly declares no such tokens, and with
``bus.access`` on the clients' own tokens are refused (so no one poses as a daemon publisher),
so neither is counted. The bound is for amrd's clients (amrctl, the viewer, the recorder,
``amrd.client`` scripts): a tool publishing on ever new topics cannot grow the daemon without
end. Links over TCP (``tcp/``, ``tls/``, ``ws/``) can be closed; a session on another link kind
is logged as refused but stays open.
"""

from __future__ import annotations

import collections
import ipaddress
import os
import socket
import threading
import time
from typing import Any

import structlog
import zenoh

_log = structlog.get_logger("amrd.bus")

_STREAM_LINKS = ("tcp/", "tls/", "ws/")
# zenoh ids remembered: banned ones (for their reconnections) and those announcing topics
MAX_BANNED = 256
MAX_BAN_S = 86400.0
MAX_TRACKED_SESSIONS = 1024


def _host_port(locator: str) -> tuple[str, int] | None:
    """``tcp/127.0.0.1:7447`` or ``tls/[::1]:7447`` -> (normalized address, port); None for other kinds."""
    if not locator.startswith(_STREAM_LINKS):
        return None
    addr = locator.split("/", 1)[1].split("?", 1)[0].split("#", 1)[0]
    host, _, port = addr.rpartition(":")
    try:
        return str(ipaddress.ip_address(host.strip("[]"))), int(port)
    except ValueError:
        return None


def _normal(addr: tuple[Any, ...]) -> tuple[str, int]:
    host = str(addr[0]).split("%", 1)[0]
    ip = ipaddress.ip_address(host)
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return str(ip), int(addr[1])


def shut_down_socket(local: str, remote: str) -> bool:
    """Shut down this process's TCP socket whose ends are the locators ``local`` and ``remote``
    (zenoh's link of a session): zenoh's reader sees the connection end and closes the
    transport. True when a socket was found and shut down."""
    ends = _host_port(local), _host_port(remote)
    if ends[0] is None or ends[1] is None:
        return False
    for name in os.listdir("/proc/self/fd"):
        try:
            if not os.readlink(f"/proc/self/fd/{name}").startswith("socket:"):
                continue
            dup = os.dup(int(name))
        except (OSError, ValueError):
            continue  # closed meanwhile
        try:
            s = socket.socket(fileno=dup)
        except OSError:
            os.close(dup)
            continue
        try:
            if s.family in (socket.AF_INET, socket.AF_INET6) and s.type == socket.SOCK_STREAM \
                    and _normal(s.getsockname()) == ends[0] and _normal(s.getpeername()) == ends[1]:
                s.shutdown(socket.SHUT_RDWR)  # the shared socket, not just our duplicate
                return True
        except OSError:
            pass  # not connected (a listener) or already gone
        finally:
            s.close()
    return False


class SessionWatch:
    """Counts each remote amrd session's topics (its liveliness tokens) and refuses a session
    over the bound (see the module doc). Runs on zenoh's callback threads; ``close()`` stops it."""

    def __init__(self, session: zenoh.Session, prefix: str, max_declarations: int, ban_s: float) -> None:
        self._session = session
        self._zid = str(session.zid())
        self._prefix = prefix
        self.max_declarations = max_declarations
        self.ban_s = ban_s
        self._lock = threading.Lock()
        self._banned: collections.OrderedDict[str, float] = collections.OrderedDict()  # zid -> banned until (monotonic)
        self._offences: dict[str, int] = {}  # zid -> times refused (kept while it is remembered as banned)
        # remote zid -> its token keys, at most bound + 1 each (the watch's own memory is bounded too)
        self._topics: dict[str, set[str]] = {}
        self.refused = 0         # sessions refused for their declarations
        self.kept_out = 0        # reconnections of a banned session closed at once
        self.last_refused = ""
        self._closed = False
        self._links = session.info.declare_link_events_listener(self._on_link_event)
        self._tokens = [session.liveliness().declare_subscriber(f"{prefix}/{kind}/*/**", self._on_token, history=True)
                        for kind in ("@pub", "@srv")]

    def counts(self) -> dict[str, int]:
        """Remote zid -> topics it announces now (capped at the bound + 1)."""
        with self._lock:
            return {zid: len(keys) for zid, keys in self._topics.items()}

    # --- zenoh's callback threads ---------------------------------------------------------
    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        zid = key[len(self._prefix) + 1:].split("/", 2)[1]
        if zid == self._zid:
            return
        over = False
        with self._lock:
            keys = self._topics.setdefault(zid, set())
            if sample.kind == zenoh.SampleKind.DELETE:
                keys.discard(key)
                if not keys:
                    del self._topics[zid]
            elif len(keys) <= self.max_declarations:
                keys.add(key)
                over = len(keys) > self.max_declarations
            while len(self._topics) > MAX_TRACKED_SESSIONS:  # ids nobody connects with any more
                del self._topics[next(iter(self._topics))]
        if over and not self._closed:
            self.refuse(zid, self.max_declarations + 1)

    def _on_link_event(self, event: Any) -> None:
        if event.kind != zenoh.SampleKind.PUT:
            return
        link = event.link
        zid = str(link.zid)
        with self._lock:
            until = self._banned.get(zid)
        if until is not None and time.monotonic() < until and shut_down_socket(str(link.src), str(link.dst)):
            with self._lock:
                self.kept_out += 1

    def refuse(self, zid: str, declared: int) -> int:
        """Ban ``zid`` for ``ban_s`` and close its links; returns how many were closed. A session
        already banned (its refused link not gone yet) is closed again, not counted again."""
        links = [link for link in self._session.info.links() if str(link.zid) == zid]
        with self._lock:
            now = time.monotonic()
            again = self._banned.get(zid, 0.0) > now
            # a session back after its ban declares its whole, grown set again at once: each
            # offence doubles its ban, so the bursts come ever rarer (at most a day apart)
            offences = self._offences.get(zid, 0) + (0 if again else 1)
            self._offences[zid] = offences
            ban_s = min(self.ban_s * 2.0 ** (offences - 1), MAX_BAN_S)
            self._banned[zid] = now + ban_s
            self._banned.move_to_end(zid)
            while len(self._banned) > MAX_BANNED:
                self._offences.pop(self._banned.popitem(last=False)[0], None)
            self._topics.pop(zid, None)
        closed = sum(shut_down_socket(str(link.src), str(link.dst)) for link in links)
        if again:
            return closed
        where = ", ".join(str(link.dst) for link in links) or "no link left"
        with self._lock:
            self.refused += 1
            self.last_refused = f"{zid} ({where}): over {self.max_declarations} topics"
        _log.warning("bus_session_refused", zid=zid, topics=declared, bound=self.max_declarations, links=where,
                     closed=closed, banned_s=ban_s, offence=offences,
                     hint="a client publishing on ever new topics; raise bus.limits.max_declarations_per_session if legitimate")
        if links and not closed:
            _log.error("bus_session_not_closed", zid=zid, links=where,
                       error="only tcp/, tls/ and ws/ links can be closed by the daemon")
        return closed

    def stats(self) -> dict[str, Any]:
        with self._lock:
            now = time.monotonic()
            banned = sum(until > now for until in self._banned.values())
            most = max((len(k) for k in self._topics.values()), default=0)
            sessions = len(self._topics)
            return {"sessions": sessions, "max_topics": most, "bound": self.max_declarations, "refused": self.refused,
                    "kept_out": self.kept_out, "banned": banned, "last_refused": self.last_refused}

    def close(self) -> None:
        self._closed = True
        for sub in self._tokens:
            try:
                sub.undeclare()
            except Exception:
                pass
        try:
            self._links.undeclare()
        except Exception:
            pass
