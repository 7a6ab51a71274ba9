"""One picture of what the robot knows (``amrctl snapshot OUT.png``): the map, the obstacle layer,
the particles, the planned path, the tracker target, the latest scan in the map frame, the robot's
footprint at its pose with the 95 % covariance ellipse. For a terminal user without Foxglove.

``collect`` takes the newest message of each topic from a bus (waiting up to a time limit for the
ones that matter); ``render`` is pure drawing (matplotlib, Agg), messages in, PNG bytes out.
"""

from __future__ import annotations

import asyncio
import io
import math
from typing import Any

import numpy as np

from ..messages import types as t
from ..messages.queries import MapRequest

TOPICS = {"map": t.OccupancyGridMsg, "costmap/obstacles": t.OccupancyGridMsg, "scan": t.LaserScan, "pose": t.Pose,
          "amcl/pose": t.Pose, "amcl/particles": t.ParticleCloud, "path": t.Path, "tracker/target": t.TrackerTarget}
NEEDED = ("map", "pose")


async def collect(bus: Any, wait_s: float = 3.0) -> dict[str, Any]:
    """The newest message of each of ``TOPICS`` seen within ``wait_s`` (at least ``map`` and
    ``pose`` are waited for; the map is also asked of the map server's queryable)."""
    subs = {topic: bus.subscribe(topic, typ, maxsize=1) for topic, typ in TOPICS.items()}
    got: dict[str, Any] = {}
    try:
        with_map = asyncio.ensure_future(_query_map(bus, wait_s))
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait_s
        while loop.time() < deadline:
            for topic, sub in subs.items():
                m = sub.latest()
                if m is not None:
                    got[topic] = m
            # a whole scan period for the scan and the particles once the essentials are in
            if all(k in got for k in NEEDED) and "scan" in got and loop.time() > deadline - wait_s / 2:
                break
            await asyncio.sleep(0.05)
        if "map" not in got:
            m = await with_map
            if m is not None:
                got["map"] = m
        with_map.cancel()
    finally:
        for s in subs.values():
            s.close()
    return got


async def _query_map(bus: Any, timeout_s: float) -> Any:
    from ..bus import BusError

    try:
        reply = await bus.query("map", MapRequest(), timeout=timeout_s)
    except (BusError, TimeoutError):
        return None
    raw = reply.get("map") if isinstance(reply, dict) else None
    if isinstance(raw, (bytes, bytearray)):
        try:
            return t.OccupancyGridMsg.decode(bytes(raw))
        except Exception:  # noqa: BLE001 - a reply we do not understand: no map
            return None
    return None


def _compose(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def render(msgs: dict[str, Any], *, footprint: tuple[float, float, float] = (0.38, 0.15, 0.23),
           laser_mount: tuple[float, float, float] = (0.1, 0.0, 0.0), title: str = "") -> bytes:
    """PNG bytes of the picture; ``msgs`` by topic (any may be missing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    try:
        m = msgs.get("map")
        if m is not None:
            rows, cols = m.data.shape
            img = np.full((rows, cols), 0.75)  # unknown: grey
            img[m.data == 0] = 1.0
            occ = m.data > 0
            img[occ] = 1.0 - m.data[occ] / 100.0
            ax.imshow(img, cmap="gray", vmin=0, vmax=1, origin="lower", interpolation="nearest",
                      extent=(m.origin_x, m.origin_x + cols * m.resolution, m.origin_y, m.origin_y + rows * m.resolution))
        c = msgs.get("costmap/obstacles")
        if c is not None:
            rows, cols = c.data.shape
            overlay = np.ma.masked_where(c.data <= 50, np.ones(c.data.shape))
            ax.imshow(overlay, cmap="winter", alpha=0.45, origin="lower", interpolation="nearest",
                      extent=(c.origin_x, c.origin_x + cols * c.resolution, c.origin_y, c.origin_y + rows * c.resolution))
        pc = msgs.get("amcl/particles")
        if pc is not None and len(pc.poses):
            ax.scatter(pc.poses[:, 0], pc.poses[:, 1], s=1.5, c="tab:red", alpha=0.5, linewidths=0, label=f"particles ({len(pc.poses)})")
        path = msgs.get("path")
        if path is not None and len(path.points):
            ax.plot(path.points[:, 0], path.points[:, 1], "-", color="tab:green", lw=1.5, label="path")
        tgt = msgs.get("tracker/target")
        if tgt is not None:
            ax.plot([tgt.x], [tgt.y], "o", color="gold", mec="k", ms=7, label="tracker target")
        pose = msgs.get("pose") or msgs.get("amcl/pose")
        if pose is not None:
            robot = (pose.x, pose.y, pose.theta)
            scan = msgs.get("scan")
            if scan is not None and len(scan.range):
                lx, ly, lt = _compose(robot, laser_mount)
                a = scan.angle.astype(np.float64) + lt
                r = scan.range.astype(np.float64)
                ax.scatter(lx + r * np.cos(a), ly + r * np.sin(a), s=2, c="tab:blue", linewidths=0, label="scan")
            front, rear, half = footprint
            corners = [(front, half), (-rear, half), (-rear, -half), (front, -half)]
            ax.add_patch(Polygon([_compose(robot, (x, y, 0.0))[:2] for x, y in corners], closed=True, fill=False,
                                 ec="tab:purple", lw=1.5, label="footprint"))
            ax.arrow(pose.x, pose.y, 0.4 * math.cos(pose.theta), 0.4 * math.sin(pose.theta), width=0.02,
                     color="tab:purple", length_includes_head=True)
            cov_pose = msgs.get("amcl/pose") or pose
            from .viewer import covariance_ellipse

            e = covariance_ellipse(cov_pose.covariance[:2, :2]) + np.array([cov_pose.x, cov_pose.y])
            if np.ptp(e[:, 0]) > 0:
                ax.add_patch(Polygon(e, closed=True, fill=False, ec="tab:orange", lw=1, label="95 % position"))
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, map)")
        ax.set_ylabel("y (m, map)")
        if title:
            ax.set_title(title)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="upper right", fontsize=7, markerscale=1.5)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", bbox_inches="tight")
        return buf.getvalue()
    finally:
        plt.close(fig)
