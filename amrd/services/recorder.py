"""``recorder``: the daemon's flight recorder (config ``recorder``): every message of
``recorder.topics`` into rotating MCAP files in ``recorder.folder`` (raw bus payloads plus the
ROS 2 views), a new file past ``rotate_size_mb`` or ``rotate_period_s``, the oldest beyond
``max_files`` deleted. Below ``min_free_mb`` of free disk space, or after a write error (a full
disk), it stops writing, closes its file (readable) and is degraded with the reason; it starts a
new file when there is room again.

The recording runs in a child process, ``amrd record --folder ...`` connected to the daemon's own
loopback endpoint (the first ``tcp/`` or ``unixsock-stream/`` of ``bus.listen``), at a lower CPU
priority (``recorder.nice``): decoding, the ROS 2 conversions and compression never take the
daemon's GIL, so "recorder on" costs the daemon what any subscriber on the bus costs (zenoh's
send path), the same as ``amrd record`` run by hand. The child prints its state once a second; a
child that exits is a crash of this service (restarted with the supervisor's backoff); stopping the
service stops the child cleanly (SIGTERM: the file is closed with its summary). The child runs
under the daemon's malloc policy (the ``allocator`` section: its arena cap and thresholds as
glibc's environment variables, its periodic trim as ``--trim-period-s``).

Health: state recording/paused, file, file_bytes, files_opened, files_deleted, messages,
skipped (while paused), write_errors, free_mb, drops (subscription overflows), pid, and the
child's rss_mb, malloc_arenas and malloc_trims.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from collections import deque
from typing import Any

from .. import allocator
from ..service import Service

_STATUS_PERIOD_S = 1.0
_KILL_AFTER_S = 20.0


class RecorderSetupError(RuntimeError):
    """The recorder cannot run with this configuration (the text says what to change)."""


def loopback_endpoint(bus: Any) -> str:
    """The endpoint of ``bus`` (a ``BusConfig``) a process on this machine connects to: the first
    ``tcp/`` or ``unixsock-stream/`` listen endpoint, a wildcard host replaced by loopback."""
    if bus.mode == "client":
        raise RecorderSetupError("recorder: the daemon's bus is in client mode (it listens on nothing); "
                                 "the recorder process needs a bus.listen endpoint on this machine")
    for ep in bus.listen:
        proto, _, addr = ep.partition("/")
        if proto == "unixsock-stream":
            return ep
        if proto == "tcp":
            host, _, port = addr.rpartition(":")
            host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}.get(host, host)
            return f"tcp/{host}:{port}"
    raise RecorderSetupError(f"recorder: bus.listen has no tcp/ or unixsock-stream/ endpoint for the recorder process "
                             f"(listen: {', '.join(bus.listen) or 'none'}); add one on loopback, e.g. tcp/127.0.0.1:7447")


def _check_access(config: Any) -> None:
    """With access control on, a loopback session has ``bus.access.local_role``: it must may
    subscribe to every recorded pattern, or the recording would be empty without an error."""
    import zenoh

    access = config.bus.access
    if not access.enabled:
        return
    if access.local_role is None:
        raise RecorderSetupError("recorder: bus.access is enabled and bus.access.local_role is unset, so the recorder "
                                 "process (a loopback session) may receive nothing; set local_role to a role that "
                                 "subscribes to the recorded topics")
    allowed = [zenoh.KeyExpr(f"x/{t}") for t in access.roles[access.local_role].subscribe]
    for topic in config.recorder.topics:
        if not any(a.includes(zenoh.KeyExpr(f"x/{topic}")) for a in allowed):
            raise RecorderSetupError(f"recorder: topic {topic!r} is not in the subscribe list of bus.access.local_role "
                                     f"{access.local_role!r}: the recorder process would not receive it")


def recorder_environment(config: Any) -> dict[str, str]:
    """The child's environment: the daemon's, with the ``allocator`` section's arena cap and
    thresholds as glibc's variables (in force from the child's first allocation, before its
    zenoh threads exist; its periodic trim is ``--trim-period-s``)."""
    a = config.allocator
    return allocator.child_environment(a.arena_max, a.mmap_threshold_kb * 1024, a.trim_threshold_kb * 1024)


def recorder_command(config: Any) -> list[str]:
    """The ``amrd record`` command line of the daemon's recorder child."""
    cfg, bus, mount = config.recorder, config.bus, config.robot.laser
    cmd = [sys.executable, "-m", "amrd", "record", "--connect", loopback_endpoint(bus), "--robot", config.robot_id,
           "--prefix", bus.key_prefix, "--topics", *cfg.topics, "--folder", cfg.folder, "--file-prefix", cfg.file_prefix,
           "--rotate-size-mb", repr(cfg.rotate_size_mb), "--rotate-period-s", repr(cfg.rotate_period_s),
           "--max-files", str(cfg.max_files), "--min-free-mb", repr(cfg.min_free_mb),
           "--min-free-name", "recorder.min_free_mb",
           "--disk-check-period-s", repr(cfg.disk_check_period_s), "--compression", cfg.compression,
           "--chunk-size-kib", str(cfg.chunk_size_kib), "--chunk-period-s", repr(cfg.chunk_period_s),
           "--laser-mount", repr(mount.x_m), repr(mount.y_m), repr(mount.theta_rad),
           "--status-period-s", repr(_STATUS_PERIOD_S), "--nice", str(cfg.nice),
           "--trim-period-s", repr(config.allocator.trim_period_s), "--stop-with-parent", "--quiet"]
    return cmd + ([] if cfg.ros_views else ["--no-ros-views"])


def recorder_process(config: Any) -> tuple[list[str], dict[str, Any]]:
    """How the daemon starts its recorder child: the command line and the keywords of the
    process's creation beside its pipes (``subprocess.Popen`` and
    ``asyncio.create_subprocess_exec`` take both): the allocator policy's environment, and a
    session of its own (a Ctrl-C of the daemon is the daemon's to pass on). Benchmarks start the
    child through this too, so that what they measure is the child the daemon runs."""
    return recorder_command(config), {"env": recorder_environment(config), "start_new_session": True}


class RecorderService(Service):
    kind = "recorder"
    critical = False  # a lost recording cannot make motion unsafe

    async def start(self) -> None:
        _check_access(self.config)
        cmd, how = recorder_process(self.config)
        self._stderr: deque[str] = deque(maxlen=20)
        self.proc = await asyncio.create_subprocess_exec(*cmd, stdin=asyncio.subprocess.DEVNULL,
                                                         stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, **how)
        self.health.set("pid", self.proc.pid)
        self._stderr_task = asyncio.ensure_future(self._read_stderr())
        # the first status line comes once the child is subscribed: messages from then on are recorded
        status = await self._next_status()
        if status is None:
            raise RuntimeError(self._exit_text("before it was recording"))
        self._apply(status)

    async def run(self) -> None:
        while (status := await self._next_status()) is not None:
            self._apply(status)
        raise RuntimeError(self._exit_text("while recording"))

    async def stop(self) -> None:
        proc = getattr(self, "proc", None)
        if proc is None:
            return
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            # within the supervisor's stop_timeout_s; a child still closing its file then is left
            # to finish (it had SIGTERM), and killed only if it still runs _KILL_AFTER_S later
            try:
                async with asyncio.timeout(0.8 * self.config.supervisor.stop_timeout_s):
                    while (status := await self._next_status()) is not None:
                        self._apply(status)  # the last line says "stopped" with the final counters
                    await proc.wait()
            except TimeoutError:
                self.log.warning("recorder process still closing its file; left to finish", pid=proc.pid,
                                 kill_after_s=_KILL_AFTER_S)
                asyncio.get_running_loop().call_later(_KILL_AFTER_S, self._kill_if_running, proc)
        self._stderr_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._stderr_task

    @staticmethod
    def _kill_if_running(proc: asyncio.subprocess.Process) -> None:
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()

    # --- the child's status lines --------------------------------------------------------------
    async def _next_status(self) -> dict[str, Any] | None:
        """The next status line of the child; None when its stdout ended (it exited)."""
        assert self.proc.stdout is not None
        while line := await self.proc.stdout.readline():
            try:
                status = json.loads(line)
            except ValueError:
                self.health.error(f"recorder process printed a line that is not its status: {line[:200]!r}")
                continue
            if isinstance(status, dict):
                return status
        await self.proc.wait()
        await asyncio.sleep(0)  # the stderr reader takes the child's last words
        return None

    def _apply(self, st: dict[str, Any]) -> None:
        for key in ("state", "file", "file_bytes", "files_opened", "files_deleted", "messages", "skipped",
                    "write_errors", "free_mb", "drops", "lost", "rss_mb", "malloc_arenas", "malloc_trims"):
            if key in st:
                self.health.set(key, st[key])
        reason = st.get("reason") or ""
        if reason:
            if self.health.degraded_reason != reason:
                self.log.warning("recording stopped", reason=reason)
            self.health.degrade(reason)
        else:
            self.health.recover()

    async def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        while line := await self.proc.stderr.readline():
            self._stderr.append(line.decode(errors="replace").rstrip())

    def _exit_text(self, when: str) -> str:
        tail = " | ".join(t for t in self._stderr if t)[-600:]
        return f"the recorder process exited {when} (code {self.proc.returncode})" + (f": {tail}" if tail else "")
