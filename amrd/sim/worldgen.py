"""The true worlds shipped in ``etc/maps`` (regenerate with ``python -m amrd.sim.worldgen``).

``seed_room``: a replica of the seed's final-test environment (Fig. 6.3, §6.2): a closed room
with a central obstacle; the robot starts bottom-left at the map origin (the seed's map frame is
the mapping start point, §4.3) and the goal is top-right behind the obstacle. A pillar, a cabinet
and a wall niche break the room's symmetry, as the real panels and furniture did; without them
global localization in a rectangle is ambiguous by construction.

``hospital_floor``: 2048 x 2048 cells at 0.05 m (102.4 m square, the seed's map size): corridors,
rooms with doors, furniture, deterministic from a seed.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from ..maps.grid import OccupancyGrid
from ..maps.io import save_map

RES = 0.05
SEED_ROOM_START = (0.0, 0.0, 0.0)
SEED_ROOM_GOAL = (3.8, 2.8)


class _Canvas:
    def __init__(self, width_m: float, height_m: float, origin: tuple[float, float], res: float = RES) -> None:
        self.res = res
        self.origin = origin
        self.data = np.full((int(round(height_m / res)), int(round(width_m / res))), -1, dtype=np.int8)

    def _idx(self, x0, y0, x1, y1):
        ox, oy = self.origin
        c0 = int(round((min(x0, x1) - ox) / self.res))
        c1 = int(round((max(x0, x1) - ox) / self.res))
        r0 = int(round((min(y0, y1) - oy) / self.res))
        r1 = int(round((max(y0, y1) - oy) / self.res))
        h, w = self.data.shape
        return slice(max(r0, 0), min(r1, h)), slice(max(c0, 0), min(c1, w))

    def fill(self, x0, y0, x1, y1, value: int) -> None:
        self.data[self._idx(x0, y0, x1, y1)] = value

    def box_walls(self, x0, y0, x1, y1, t: float) -> None:
        """Walls of thickness t inside the rectangle's outline."""
        self.fill(x0, y0, x1, y0 + t, 100)
        self.fill(x0, y1 - t, x1, y1, 100)
        self.fill(x0, y0, x0 + t, y1, 100)
        self.fill(x1 - t, y0, x1, y1, 100)

    def grid(self) -> OccupancyGrid:
        return OccupancyGrid(self.data.copy(), self.res, (self.origin[0], self.origin[1], 0.0))


def seed_room() -> OccupancyGrid:
    t = 0.10  # wall thickness
    c = _Canvas(7.2, 6.2, (-1.6, -1.6))
    # interior x in [-0.5, 4.5], y in [-0.5, 3.5]; walls outside it
    c.fill(-0.5 - t, -0.5 - t, 4.5 + t, 3.5 + t, 100)
    c.fill(-0.5, -0.5, 4.5, 3.5, 0)
    c.fill(1.5, 0.9, 2.7, 2.2, 100)        # central obstacle (off-centre, as in Fig. 6.3)
    c.fill(-0.5, 2.3, -0.25, 2.65, 100)    # pillar on the left wall
    c.fill(3.3, -0.5, 4.0, -0.2, 100)      # cabinet against the bottom wall
    c.fill(0.8, 3.5, 1.6, 3.5 + t, 0)      # niche in the top wall ...
    c.fill(0.8, 3.5 + t, 1.6, 3.5 + 2 * t + 0.2, 100)
    c.fill(0.8 - t, 3.5, 0.8, 3.5 + 2 * t + 0.2, 100)
    c.fill(1.6, 3.5, 1.6 + t, 3.5 + 2 * t + 0.2, 100)
    c.fill(0.8, 3.5, 1.6, 3.5 + t + 0.2, 0)
    return c.grid()


def hospital_floor(seed: int = 7) -> OccupancyGrid:
    rng = np.random.default_rng(seed)
    size = 2048 * RES
    c = _Canvas(size, size, (0.0, 0.0))
    wall = 0.15
    bx0, by0, bx1, by1 = 2.0, 2.0, size - 2.0, size - 2.0
    c.fill(bx0, by0, bx1, by1, 0)
    c.box_walls(bx0, by0, bx1, by1, 0.3)
    half = 1.3  # corridors 2.6 m wide
    hcorr = [18.0, 51.0, 84.0]
    vcorr = [14.0, 51.0, 88.0]
    ys = [by0 + 0.3] + [v for yc in hcorr for v in (yc - half, yc + half)] + [by1 - 0.3]
    xs = [bx0 + 0.3] + [v for xc in vcorr for v in (xc - half, xc + half)] + [bx1 - 0.3]
    ybands = [(ys[i], ys[i + 1]) for i in range(0, len(ys), 2)]
    xbands = [(xs[i], xs[i + 1]) for i in range(0, len(xs), 2)]
    for (y0, y1) in ybands:
        for (x0, x1) in xbands:
            _room_block(c, rng, x0, y0, x1, y1, wall, open_bottom=y0 > by0 + 1, open_top=y1 < by1 - 1,
                        open_left=x0 > bx0 + 1, open_right=x1 < bx1 - 1)
    # a lobby with pillars where the middle corridors cross
    for px in (47.5, 54.5):
        for py in (47.5, 54.5):
            c.fill(px - 0.3, py - 0.3, px + 0.3, py + 0.3, 100)
    c.fill(49.0, 49.0, 53.0, 53.0, 0)
    return c.grid()


def _room_block(c: _Canvas, rng, x0, y0, x1, y1, wall, *, open_bottom, open_top, open_left, open_right) -> None:
    """Rooms in two rows; each room has a door on the corridor side of its row."""
    c.box_walls(x0, y0, x1, y1, wall)
    ymid = 0.5 * (y0 + y1)
    c.fill(x0, ymid - wall / 2, x1, ymid + wall / 2, 100)
    for row_lo, row_hi, door_at_bottom in ((y0, ymid, True), (ymid, y1, False)):
        x = x0
        while x < x1 - 1.0:
            width = float(rng.uniform(3.5, 6.5))
            xe = min(x + width, x1)
            if x1 - xe < 3.0:
                xe = x1
            if xe < x1:
                c.fill(xe - wall / 2, row_lo, xe + wall / 2, row_hi, 100)
            door_c = float(rng.uniform(x + 0.8, max(x + 0.9, xe - 1.8)))
            if door_at_bottom and open_bottom:
                c.fill(door_c, row_lo - 0.01, door_c + 1.0, row_lo + wall + 0.01, 0)
            elif not door_at_bottom and open_top:
                c.fill(door_c, row_hi - wall - 0.01, door_c + 1.0, row_hi + 0.01, 0)
            else:  # no corridor on that side: door to the side corridor if the room touches it
                if open_left and x == x0:
                    yd = 0.5 * (row_lo + row_hi)
                    c.fill(x0 - 0.01, yd - 0.5, x0 + wall + 0.01, yd + 0.5, 0)
                elif open_right and xe == x1:
                    yd = 0.5 * (row_lo + row_hi)
                    c.fill(x1 - wall - 0.01, yd - 0.5, x1 + 0.01, yd + 0.5, 0)
                else:  # interior door into the neighbour room of the other row
                    c.fill(door_c, (ymid - wall) if door_at_bottom is False else (ymid - wall), door_c + 1.0, ymid + wall, 0)
            # furniture: beds or cabinets along the back wall, away from the door
            back_y = row_hi - wall if door_at_bottom else row_lo + wall
            for _ in range(int(rng.integers(0, 3))):
                fw = float(rng.uniform(0.6, 1.2))
                fd = float(rng.uniform(0.5, 2.0))
                fx = float(rng.uniform(x + wall + 0.2, max(x + wall + 0.3, xe - wall - fw - 0.2)))
                if door_at_bottom:
                    c.fill(fx, back_y - fd, fx + fw, back_y, 100)
                else:
                    c.fill(fx, back_y, fx + fw, back_y + fd, 100)
            x = xe


WORLDS = {"seed_room": seed_room, "hospital_floor": hospital_floor}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="write the shipped true worlds as ROS map_server maps")
    p.add_argument("--out", default="etc/maps", help="output folder")
    p.add_argument("names", nargs="*", default=list(WORLDS))
    args = p.parse_args(argv)
    for name in args.names:
        path = save_map(WORLDS[name](), os.path.join(args.out, name + ".yaml"))
        print(path)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
