"""map_server over a real zenoh loopback session: publishes and serves the map, map/load keeps the
previous map on every bad file."""

import asyncio
import contextlib
import os

import numpy as np
import pytest
import structlog

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.maps import OccupancyGrid, load_map, save_map
from amrd.messages.queries import Refusal
from amrd.messages.types import OccupancyGridMsg
from amrd.service import HealthCounters, ServiceContext
from amrd.services.map_server import MapServerService

from conftest import free_tcp_port

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED_ROOM = os.path.join(REPO, "etc", "maps", "seed_room.yaml")


@contextlib.asynccontextmanager
async def running(service_cls, config, bus, clock, start_timeout_s: float = 30.0):
    scope = bus.scoped(service_cls.kind)  # what the daemon hands a service
    ctx = ServiceContext(name=service_cls.kind, config=config, bus=scope, clock=clock,
                         log=structlog.get_logger().bind(service=service_cls.kind), health=HealthCounters())
    svc = service_cls(ctx)
    await asyncio.wait_for(svc.start(), start_timeout_s)
    task = asyncio.create_task(svc.run())
    try:
        yield svc
    finally:
        crashed = task.done() and not task.cancelled() and task.exception() is not None
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await asyncio.wait_for(svc.stop(), 10)
        scope.close()
        if crashed:  # a service whose run() raised must fail the test, not hide behind a timeout
            raise task.exception()


@contextlib.asynccontextmanager
async def buses(extra=None):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    d = {"bus": {"listen": [endpoint], "multicast_scouting": False},
         "map_server": {"map_file": SEED_ROOM, "publish_period_s": 0.3}}
    for k, v in (extra or {}).items():
        d.setdefault(k, {}).update(v)
    config = config_from_dict(d)
    daemon = Bus(config)
    client = None
    try:
        client = Bus.client(endpoint)
        yield config, daemon, client
    finally:
        if client is not None:
            client.close()
        daemon.close()


async def test_map_published_periodically_and_served_as_a_queryable():
    async with buses() as (config, bus, client):
        want = load_map(SEED_ROOM).grid
        async with running(MapServerService, config, bus, Clock()) as svc:
            sub = client.subscribe("map", OccupancyGridMsg, maxsize=2)
            msg = await sub.get(timeout=5)  # a late joiner still gets it (periodic)
            assert np.array_equal(msg.data, want.data) and msg.resolution == want.resolution
            assert (msg.origin_x, msg.origin_y, msg.origin_yaw) == want.origin and msg.name == "seed_room"
            reply = await client.query("map", {}, timeout=5)
            assert reply["ok"] and reply["name"] == "seed_room" and reply["width"] == want.width
            served = OccupancyGridMsg.decode(reply["map"])
            assert np.array_equal(served.data, want.data)
            assert svc.health.counters["published"] >= 2
            sub.close()


async def test_map_load_keeps_the_previous_map_on_errors(tmp_path):
    (tmp_path / "broken.yaml").write_text("image: [oops\n")
    (tmp_path / "noimage.yaml").write_text("image: nothere.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    (tmp_path / "fake.pgm").write_bytes(b"P5 garbage")
    (tmp_path / "notimage.yaml").write_text("image: fake.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    data = np.zeros((10, 12), dtype=np.int8)
    data[4, :] = 100
    save_map(OccupancyGrid(data, 0.1, (1.0, 2.0, 0.0)), tmp_path / "corridor")
    async with buses({"slam": {"map_dir": str(tmp_path)}}) as (config, bus, client):
        async with running(MapServerService, config, bus, Clock()) as svc:
            for name, words, named in [("broken", "malformed YAML", "broken.yaml"),
                                       ("noimage", "does not exist", "nothere.pgm"),
                                       ("notimage.yaml", "cannot read image", "fake.pgm"),
                                       ("absent", "does not exist", "absent.yaml")]:
                reply = await client.query("map/load", {"name": name}, timeout=5)
                refusal = Refusal.from_wire(reply)  # the typed refusal, the map still served named
                assert reply["ok"] is False and refusal.reason == ("no_such_map" if name == "absent" else "bad_map")
                assert words in refusal.error and named in refusal.error
                assert refusal.detail == {"kept": "seed_room"}
            reply = await client.query("map/load", {}, timeout=5)
            assert reply["ok"] is False and "name" in reply["error"]
            still = await client.query("map", {}, timeout=5)
            assert still["name"] == "seed_room"
            assert svc.health.counters["load_failures"] == 4
            sub = client.subscribe("map", OccupancyGridMsg, maxsize=4)
            reply = await client.query("map/load", {"name": "corridor"}, timeout=5)
            assert reply["ok"] and reply["name"] == "corridor" and (reply["width"], reply["height"]) == (12, 10)
            for _ in range(10):
                msg = await sub.get(timeout=5)
                if msg.name == "corridor":
                    break
            assert np.array_equal(msg.data, data) and (msg.origin_x, msg.origin_y) == (1.0, 2.0)
            sub.close()


async def test_map_load_only_by_name_from_the_map_folder(tmp_path):
    folder = tmp_path / "maps"
    data = np.zeros((10, 12), dtype=np.int8)
    outside = save_map(OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0)), tmp_path / "secret")
    save_map(OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0)), folder / "office")
    (folder / "escape.yaml").write_text(f"image: {tmp_path / 'secret.pgm'}\nresolution: 0.1\norigin: [0, 0, 0]\n")
    (folder / "link.yaml").symlink_to(outside)
    async with buses({"slam": {"map_dir": str(folder)}}) as (config, bus, client):
        async with running(MapServerService, config, bus, Clock()) as svc:
            for request, words in [({"file": outside}, "unknown key(s) ['file']; accepted: name"),
                                   ({"name": "../secret"}, "never a path"),
                                   ({"name": "/etc/passwd"}, "never a path"),
                                   ({"name": ".hidden"}, "never a path"),
                                   ({"name": 7}, "MapLoadRequest.name: expected a string"),
                                   ({"name": "office", "extra": 1}, "unknown key(s) ['extra']"),
                                   ({"name": "escape"}, "outside the map folder"),
                                   ({"name": "link"}, "leaves the map folder")]:
                reply = await client.query("map/load", request, timeout=5)
                assert reply["ok"] is False and words in reply["error"], (request, reply)
            assert (await client.query("map", {}, timeout=5))["name"] == "seed_room"
            reply = await client.query("map/load", {"name": "office"}, timeout=5)
            assert reply["ok"] and reply["name"] == "office"
            assert svc.health.counters["loads"] == 2


async def test_bad_map_at_start_is_fatal_with_the_reason(tmp_path):
    (tmp_path / "bad.yaml").write_text("resolution: 0.05\n")
    async with buses({"map_server": {"map_file": str(tmp_path / "bad.yaml")}}) as (config, bus, client):
        ctx = ServiceContext(name="map_server", config=config, bus=bus, clock=Clock(),
                             log=structlog.get_logger(), health=HealthCounters())
        with pytest.raises(RuntimeError, match="missing required key 'image'"):
            await MapServerService(ctx).start()


async def test_the_daemon_undeclares_what_each_nav_service_declared(monkeypatch):
    """The services own no closing code: the daemon's bus scope undeclares their subscriptions and
    queryables when one stops, and before a crashed one is built again (no second declaration)."""
    from amrd.bus import BusError
    from amrd.daemon import Daemon
    from amrd.services.planner import PlannerService

    runs = {"n": 0}
    real_run = PlannerService.run

    async def crash_once(self):
        runs["n"] += 1
        if runs["n"] == 1:
            raise RuntimeError("planner crashes once on purpose")
        await real_run(self)

    monkeypatch.setattr(PlannerService, "run", crash_once)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = config_from_dict({
        "services": ["map_server", "amcl", "planner", "navigator", "controller"],
        "bus": {"listen": [endpoint], "multicast_scouting": False},
        "map_server": {"map_file": SEED_ROOM},
        "supervisor": {"backoff_initial_s": 0.05, "backoff_max_s": 0.1, "stop_timeout_s": 2.0},
    })
    declared = {"map_server": ({"map", "map/load", "map/list"}, set()),
                "amcl": ({"amcl/initial_pose", "amcl/global_localization"}, {"map", "odom", "scan"}),
                "planner": ({"plan"}, {"map", "costmap/obstacles"}),
                "navigator": ({"goal"}, {"pose", "amcl/pose", "controller/status", "map", "costmap/obstacles", "collision_monitor/state", "scan"}),
                "controller": (set(), {"pose", "amcl/pose", "path", "nav/status"})}

    def owned(d, name):
        return (sorted(q.topic for q in d.bus.queryables() if q.owner == name),
                sorted(s.topic for s in d.bus.subscriptions() if s.owner == name))

    d = Daemon(config)
    client = None
    try:
        await asyncio.wait_for(d.start(), 60)
        for _ in range(200):  # the crashed planner is back: one declaration of each, not two
            if runs["n"] >= 2 and d.runners["planner"].state == "running":
                break
            await asyncio.sleep(0.05)
        assert runs["n"] >= 2 and d.health()["planner"]["restarts"] == 1
        for name, (queryables, subs) in declared.items():
            assert owned(d, name) == (sorted(queryables), sorted(subs)), name
        client = Bus.client(endpoint)
        assert (await client.query("goal", {"op": "status"}, timeout=5))["ok"]
        for name in ("navigator", "planner", "controller", "amcl", "map_server"):
            await asyncio.wait_for(d.runners[name].stop(), 10)
            assert owned(d, name) == ([], []), name
            assert not d.bus.closed
        with pytest.raises(BusError, match="nobody serves 'goal'"):
            await client.query("goal", {"op": "status"}, timeout=1)
    finally:
        if client is not None:
            client.close()
        await asyncio.wait_for(d.stop(), 20)
