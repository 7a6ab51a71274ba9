"""Daemon-wide settings: robot id, services to run, bus, logging, supervision."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import AfterValidator, model_validator

from .base import Field, Section
from .security import AccessConfig, TlsConfig

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|serial)/[^/\s]\S*$")


def _check_endpoint(value: str) -> str:
    if not _ENDPOINT.match(value):
        raise ValueError(f"must be a zenoh endpoint <protocol>/<address> such as tcp/127.0.0.1:7447, got {value!r}")
    return value


# A zenoh locator: <protocol>/<address>[#config], e.g. tcp/127.0.0.1:7447, tls/robot.local:7447.
Endpoint = Annotated[str, AfterValidator(_check_endpoint)]


def _default_topic_limits() -> dict[str, int]:
    # commands are a few dozen bytes; a 4000 x 4000 map is 16 MB; a 16k-point scan about 0.5 MB
    return {"cmd/**": 4096, "map": 64 << 20, "slam/map": 64 << 20, "costmap/**": 16 << 20, "scan": 4 << 20}


def _default_source_rates() -> dict[str, float]:
    # a teleop stick or keyboard sends 10-30 Hz; the arbiter takes 50 Hz per topic at most
    return {"cmd/keyboard": 50.0, "cmd/vel/teleop": 50.0, "cmd/wheels": 50.0}


Congestion = Literal["block", "drop"]
Priority = Literal["real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background"]


class TopicQos(Section):
    congestion: Congestion = Field("drop", description="when the link's send queue for this priority is full: 'drop' the message after zenoh's "
                                   "wait_before_drop (1 ms; 50 ms for a message in fragments), counted by its receivers as lost (a sequence "
                                   "gap), or 'block' the put until there is room (a message that must arrive: latched state, a goal's outcome). "
                                   "A session that stops reading (a frozen client) holds a blocking put for bus.block_wait_before_close_s at "
                                   "most, then zenoh closes its link: it reconnects, gets what comes after, and counts what it missed as lost; "
                                   "meanwhile the other sessions' blocking messages of that priority wait (late, none lost) and the daemon's "
                                   "services never do (the puts wait in a sender thread)")
    priority: Priority = Field("data", description="zenoh priority: each has its own send queue on a link, the higher sent first, so a "
                               "large low-priority message does not hold back the small urgent ones behind it")


def _default_qos() -> dict[str, TopicQos]:
    # What each topic carries decides (the choice of rmw_zenoh too: drop for what is sent again
    # anyway, block for what is sent once). The map is latched: sent on a change and every
    # map publish_period_s, and a late joiner's first map (a replay, a viewer over Wi-Fi: a
    # 16 MB map in fragments never gets through 50 ms of drop budget on a slow link) must not be
    # lost; it goes at a low priority so its fragments queue behind the scans and commands. A
    # goal's transitions and feedback are each sent once: blocked, on a priority of their own
    # (they share one queue, so a feedback and the final status keep their order). The scan and
    # the commands are superseded 15-50 times a second: a late one is worse than none. The scan
    # stays at the priority of the odometry and the poses: a priority of its own would let it
    # overtake the odometry published before it, and a recording (and its replay) would hold
    # them out of order.
    return {"map": TopicQos(congestion="block", priority="data_low"),
            "slam/map": TopicQos(congestion="block", priority="data_low"),
            "nav/status": TopicQos(congestion="block", priority="interactive_low"),
            "nav/feedback": TopicQos(congestion="block", priority="interactive_low"),
            "costmap/**": TopicQos(congestion="drop", priority="data_low"),
            "cmd/**": TopicQos(congestion="drop", priority="interactive_high"),
            "scan": TopicQos(congestion="drop", priority="data")}


class BusLimitsConfig(Section):
    max_message_bytes: int = Field(1 << 20, ge=1024, le=1 << 30, description="largest payload on a topic without its own limit (bytes); larger ones are dropped before decoding and counted as decode errors")
    topic_max_bytes: dict[str, int] = Field(default_factory=_default_topic_limits, description="per-topic payload limits (bytes); topic patterns with * and **, the first match wins")
    max_request_bytes: int = Field(65536, ge=256, le=1 << 24, description="largest query request accepted by a queryable (bytes)")
    source_rate_hz: dict[str, float] = Field(default_factory=_default_source_rates, description="per publisher: most messages per second the daemon's services take on these topics (patterns with * and **, the first match wins); faster ones are held and coalesced to the newest, never dropped last (Hz); {} switches it off")
    # Off by default: zenoh's downsampling drops what comes too soon, i.e. the *newest* message,
    # so a teleop release key right after a burst would be lost (source_rate_hz keeps the newest
    # instead). Useful against floods of queries (goal, map/load) from one client.
    remote_rate_hz: dict[str, float] = Field(default_factory=dict, description="per remote session: most puts and queries per second on these topics (zenoh downsampling, drops the excess); the daemon's own services are not limited")
    # zenoh keeps ~3.5 kB per key a remote session declares, while it is open, with no bound of
    # its own; amrctl publishes on a handful of topics, the viewer and the recorder on none
    max_declarations_per_session: int = Field(500, ge=0, le=1_000_000, description="most topics one remote amrd session may publish on or serve (counted by its liveliness tokens); a session over it is closed and kept out for refused_session_ban_s (0: no bound)")
    refused_session_ban_s: float = Field(60.0, ge=0.0, le=86400.0, description="how long a session refused for its declarations is kept out, doubled at each new offence of the same session (s): its reconnections are closed at once")

    @model_validator(mode="after")
    def _sane(self) -> BusLimitsConfig:
        for topic, n in self.topic_max_bytes.items():
            if not 64 <= n <= 1 << 30:
                raise ValueError(f"topic_max_bytes.{topic}: must be 64..{1 << 30} bytes, got {n}")
        for name, rates in (("remote_rate_hz", self.remote_rate_hz), ("source_rate_hz", self.source_rate_hz)):
            for topic, hz in rates.items():
                if not 0 < hz <= 10000:
                    raise ValueError(f"{name}.{topic}: must be > 0 and <= 10000 Hz, got {hz}")
                if not topic or topic.startswith("/") or topic.endswith("/"):
                    raise ValueError(f"{name}: {topic!r} is not a relative topic such as 'cmd/keyboard'")
        return self

    def transport_max_bytes(self) -> int:
        """The largest message the zenoh transport reassembles at all (rx/max_message_size)."""
        return max([self.max_message_bytes, self.max_request_bytes, *self.topic_max_bytes.values()]) + 4096


class BusConfig(Section):
    mode: Literal["peer", "client", "router"] = Field("peer", description="zenoh session mode; the daemon is the hub (peer), tools connect as clients")
    listen: list[Endpoint] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"], description="zenoh listen endpoints (loopback only by default; expose remotely with tls/ and an ACL)")
    connect: list[Endpoint] = Field(default_factory=list, description="zenoh endpoints to connect to (a remote router or peer)")
    multicast_scouting: bool = Field(False, description="zenoh multicast scouting (off: explicit endpoints only)")
    key_prefix: str = Field("amr", pattern=r"^[A-Za-z0-9_-]+$", description="key expressions are <key_prefix>/<robot_id>/<topic>")
    queue_size: int = Field(8, ge=1, le=100000, description="default bounded queue per subscription (drop oldest)")
    query_timeout_s: float = Field(2.0, gt=0, description="default timeout of bus queries (s)")
    tls: TlsConfig | None = Field(None, description="certificates of the tls/ endpoints (needed as soon as one is listed)")
    access: AccessConfig = Field(default_factory=AccessConfig, description="roles and who has them (zenoh access control)")
    limits: BusLimitsConfig = Field(default_factory=BusLimitsConfig, description="message sizes and per-client rates")
    shared_memory: bool = Field(False, description="zenoh shared memory between sessions on this host (off: a local client's large "
                                "messages go over the socket; on, the daemon maps each sending client's 16 MB pool and keeps it after that client is gone)")
    qos: dict[str, TopicQos] = Field(default_factory=_default_qos, description="per topic pattern (* and **, the first match wins): "
                                     "congestion control and priority of the puts towards other sessions; a topic matching none drops "
                                     "at priority data (zenoh's default). The daemon's own services get every message whatever this says")
    # Zenoh dispatches one put to the sessions that want it one after another, and its congestion
    # control is per message, not per session: a blocking put to a session that stopped reading
    # holds the put, to the others too, until this bound, then zenoh closes that session's link.
    # zenoh's block_first (unstable) bounds the others' wait but lost a healthy client's message
    # in a measurement here, so a frozen client is let go at this bound instead.
    block_wait_before_close_s: float = Field(5.0, gt=0, le=60, description="a put of a blocking topic (bus.qos 'block') waits this long "
                                             "at most for room on a session's link that makes no progress (a client that stopped "
                                             "reading), then zenoh closes that link; the other sessions' blocking messages of that "
                                             "priority wait as long (zenoh's wait_before_close; its default, 5 s) (s)")
    remote_batch_period_s: float = Field(0.05, ge=0, le=0.5, description="a peer or router session (the daemon) sends its "
                                         "messages to other sessions (recorder, viewer, amrctl) together, at most this long after "
                                         "they were published: zenoh then writes one batch a period instead of waking its transmit "
                                         "thread for every message; its own services get each message at once; 0 sends each at once (s)")
    remote_batch_flush_topics: list[str] = Field(default_factory=lambda: ["scan", "nav/status", "nav/feedback"],
                                                 description="relative topics "
                                                 "sent to other sessions at once, with all that is held: the sensor data whose arrival "
                                                 "time a recording keeps and a replay reproduces, and a goal's transitions and feedback "
                                                 "(rare: 2 Hz at most), which a client orders against each other and against the "
                                                 "navigator's query replies (a refused goal's 'failed' status before the reply that "
                                                 "refused it, the last feedback right after the final status, as without batches)")

    @model_validator(mode="after")
    def _endpoints_fit_the_mode(self) -> BusConfig:
        for topic in self.qos:
            if not topic or topic.startswith("/") or topic.endswith("/"):
                raise ValueError(f"qos: {topic!r} is not a relative topic pattern such as 'map' or 'cmd/**'")
        if self.mode == "client" and not self.connect:
            raise ValueError("mode 'client' needs at least one bus.connect endpoint (the daemon's, e.g. tcp/127.0.0.1:7447)")
        if self.mode != "client" and not self.listen and not self.connect and not self.multicast_scouting:
            raise ValueError(f"mode {self.mode!r} with no listen or connect endpoint and scouting off cannot reach anyone")
        uses_tls = [e for e in self.listen + self.connect if e.startswith(("tls/", "quic/"))]
        if uses_tls and self.tls is None:
            raise ValueError(f"{uses_tls[0]} needs bus.tls (root_ca_file, cert_file, key_file); `amrd certs init DIR` makes a set")
        if self.access.enabled and self.mode != "client":
            if self.access.clients and (self.tls is None or not self.tls.mtls):
                raise ValueError("bus.access.clients are matched by their certificate's common name: that needs bus.tls with mtls: true")
        return self


class LoggingConfig(Section):
    level: Literal["debug", "info", "warning", "error"] = Field("info", description="log level")
    format: Literal["auto", "json", "console"] = Field("auto", description="auto: JSON lines unless stdout is a terminal")


class SupervisorConfig(Section):
    backoff_initial_s: float = Field(0.2, gt=0, description="first restart delay after a crash (s)")
    backoff_max_s: float = Field(10.0, gt=0, description="restart delay cap (s)")
    backoff_factor: float = Field(2.0, ge=1, description="delay multiplier per consecutive crash")
    max_restarts: int = Field(5, ge=0, description="crashes within window_s that mark a service failed")
    window_s: float = Field(60.0, gt=0, description="crash counting window (s)")
    health_period_s: float = Field(1.0, gt=0, description="period of health/<name> publications (s)")
    start_timeout_s: float = Field(60.0, gt=0, description="time allowed for one service's start(), not counting the time numba spends compiling kernels meanwhile (compile_timeout_s) (s); longer counts as a crash")
    compile_timeout_s: float = Field(900.0, gt=0, description="most time numba's compiling may add to one service's start_timeout_s: a cold kernel cache (a new install, a changed kernel's source) compiles in start() for minutes on a loaded or small machine (the unit's TimeoutStartSec allows 15 min) (s)")
    stop_timeout_s: float = Field(3.0, gt=0, description="time allowed for one service's stop() (s)")
    critical: dict[str, bool] = Field(default_factory=dict, description="service name -> critical or not, overriding the service's own declaration (a failed critical service stops the motors)")


class SystemdConfig(Section):
    notify: bool = Field(True, description="send READY/WATCHDOG/STOPPING/STATUS when NOTIFY_SOCKET is set (systemd Type=notify)")
    watchdog: bool = Field(True, description="send WATCHDOG=1 from the event loop at half of WATCHDOG_USEC when systemd asks for it")
    stop_watchdog_on_critical_failure: bool = Field(True, description="a failed critical service also stops the WATCHDOG=1 pings, so systemd restarts the daemon (after the motors were stopped)")
