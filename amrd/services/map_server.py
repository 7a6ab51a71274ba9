"""``map_server``: serves the robot's map (seed §5.1-5.3 read it from the PGM/YAML pair).

* Loads ``map_server.map_file`` (ROS map_server YAML + PGM/PNG) at start; a bad file at start is
  fatal (there is no previous map to keep), so the supervisor reports it.
* Publishes ``map`` (OccupancyGridMsg) at start and every ``map_server.publish_period_s``, so a
  service that starts later still gets it.
* Queryable ``map``: ``{}`` -> ``{"ok": true, "map": <OccupancyGridMsg bytes>, "name", "width",
  "height", "resolution", "origin"}``.
* Queryable ``map/load``: ``{"name": NAME}`` -> loads ``NAME.yaml`` from the map folders (first
  ``slam.map_dir``, where ``map/save`` writes, then the maps shipped in the package), by name
  only: a path, a name that leaves its folder (``..``, a symlink) or a YAML whose image lies
  outside it is refused. On any ``MapError`` replies ``{"ok": false, "error": "<file>:
  <problem>", "name": NAME}`` and keeps serving the previous map.
* Queryable ``map/list``: ``{}`` -> ``{"ok": true, "current", "current_file", "maps": [{"name",
  "file"}]}``: every ``NAME.yaml`` ``map/load`` accepts (a saved map shadows a shipped one).

Health: map (name), width, height, resolution_m, loads, load_failures, published.
"""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

from ..maps import MapError, MapFile, load_map, resolve_map_path
from ..maps.convert import grid_to_msg
from ..messages import queries as q
from ..paths import DATA_DIR
from ..service import Service


def _origin(origin) -> tuple[float, float, float]:
    return (float(origin[0]), float(origin[1]), float(origin[2]))


def _inside(folder: str, path: str) -> bool:
    folder, path = os.path.realpath(folder), os.path.realpath(path)
    return os.path.commonpath([folder, path]) == folder


class MapServerService(Service):
    kind = "map_server"

    async def start(self) -> None:
        self.period_s = self.config.map_server.publish_period_s
        self.health.set("loads", 0)
        self.health.set("load_failures", 0)
        self.health.set("published", 0)
        path = resolve_map_path(self.config.map_server.map_file)
        try:
            mf = await asyncio.to_thread(load_map, path)
        except MapError as exc:
            raise RuntimeError(f"map_server cannot load its map: {exc}") from None
        self._install(mf)
        # the daemon's bus scope undeclares these when the service stops
        self.bus.declare_queryable("map", self._on_map_query, request=q.MapRequest)
        self.bus.declare_queryable("map/load", self._on_load_query, request=q.MapLoadRequest)
        self.bus.declare_queryable("map/list", self._on_list_query, request=q.MapListRequest)
        self._publish()

    def _install(self, mf: MapFile) -> None:
        self.map_file = mf
        g = mf.grid
        # encode once per map: the periodic publication and the queries reuse the bytes
        self._msg_bytes = grid_to_msg(g, self.clock.now(), mf.name).encode()
        self.health.inc("loads")
        self.health.set("map", mf.name)
        self.health.set("file", mf.yaml_path)
        self.health.set("width", g.width)
        self.health.set("height", g.height)
        self.health.set("resolution_m", g.resolution)
        for w in mf.warnings:
            self.log.warning("map_warning", file=mf.yaml_path, warning=w)
        self.log.info("map_loaded", file=mf.yaml_path, width=g.width, height=g.height, resolution=g.resolution, origin=g.origin)

    def _publish(self) -> None:
        g = self.map_file.grid
        # a fresh stamp each time: consumers tell "same map again" from the content, not the stamp
        self.bus.publish("map", grid_to_msg(g, self.clock.now(), self.map_file.name))
        self.health.inc("published")

    async def run(self) -> None:
        while True:
            await self.clock.sleep(self.period_s)
            self._publish()

    async def _on_map_query(self, request: q.MapRequest) -> q.MapReply:
        g = self.map_file.grid
        return q.MapReply(map=self._msg_bytes, name=self.map_file.name, width=g.width, height=g.height,
                        resolution=float(g.resolution), origin=_origin(g.origin))

    def map_dirs(self) -> list[str]:
        """The map folders, first match wins: the saved maps, then the shipped ones."""
        return [self.config.slam.map_dir, str(DATA_DIR / "maps")]

    def named_maps(self) -> dict[str, str]:
        found: dict[str, str] = {}
        for d in self.map_dirs():
            if os.path.isdir(d):
                for f in sorted(Path(d).glob("*.yaml")):
                    if q.MAP_NAME.match(f.stem):
                        found.setdefault(f.stem, os.path.abspath(f))
        return found

    async def _on_list_query(self, request: q.MapListRequest) -> q.MapListReply:
        maps = await asyncio.to_thread(self.named_maps)
        return q.MapListReply(current=self.map_file.name, current_file=self.map_file.yaml_path,
                            maps=[{"name": n, "file": f} for n, f in sorted(maps.items())])

    async def _on_load_query(self, request: q.MapLoadRequest) -> q.MapLoadReply | q.Refusal:
        folders = self.map_dirs()
        name = request.name
        folder = next((d for d in folders if os.path.lexists(os.path.join(d, f"{name}.yaml"))), None)
        if folder is None:
            known = ", ".join(sorted(await asyncio.to_thread(self.named_maps))) or "none"
            error = f"no map named {name!r}: {name}.yaml does not exist in {' or '.join(folders)}; known: {known}"
            self.health.inc("load_failures")
            self.health.error(error)
            return q.Refusal(error=error, reason="no_such_map", detail={"kept": self.map_file.name})
        path = os.path.join(folder, f"{name}.yaml")
        try:
            if not _inside(folder, path):
                raise MapError(path, f"leaves the map folder {folder}")
            mf = await asyncio.to_thread(load_map, path)
            if not _inside(folder, mf.image_path):
                raise MapError(path, f"its image {mf.image_path} is outside the map folder {folder}")
        except MapError as exc:
            self.health.inc("load_failures")
            self.health.error(str(exc))
            self.log.warning("map_load_failed", name=name, error=str(exc), kept=self.map_file.name)
            return q.Refusal(error=str(exc), reason="bad_map", detail={"kept": self.map_file.name})
        self._install(mf)
        self._publish()
        g = mf.grid
        return q.MapLoadReply(name=mf.name, file=mf.yaml_path, width=g.width, height=g.height,
                            resolution=float(g.resolution), origin=_origin(g.origin))
