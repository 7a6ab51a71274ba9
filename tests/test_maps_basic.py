"""Map files, grid geometry and the shipped worlds."""

import math
import os

import numpy as np
import pytest

from amrd.maps import MapError, OccupancyGrid, image_to_map, load_map, map_to_image, save_map
from amrd.sim import worldgen
from amrd.sim.raycast import RayCaster

from conftest import SIM_OBSTACLE_THRESHOLD

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAPS = os.path.join(REPO, "etc", "maps")


def test_eq_5_3_corners_by_hand():
    # 2048 x 2048 image, R = 0.05, origin (-51.2, -51.2): the seed's hector map, frame in the middle.
    kw = dict(resolution=0.05, height=2048, origin=(-51.2, -51.2, 0.0))
    x, y = image_to_map(0, 0, center=False, **kw)          # top-left corner of the image
    assert (x, y) == pytest.approx((-51.2, 51.2))
    x, y = image_to_map(2048, 0, center=False, **kw)       # bottom-left corner = the YAML origin
    assert (x, y) == pytest.approx((-51.2, -51.2))
    x, y = image_to_map(1023, 1024, **kw)                  # centre of the pixel just above-right of the middle
    assert (x, y) == pytest.approx((0.025, 0.025))
    r, c = map_to_image(0.025, 0.025, **kw)
    assert (r, c) == pytest.approx((1023.5, 1024.5))


def test_image_map_round_trip_with_origin_yaw():
    kw = dict(resolution=0.1, height=50, origin=(1.0, -2.0, 0.7))
    rows = np.array([0, 10.25, 49.9])
    cols = np.array([3, 0.5, 17.0])
    x, y = image_to_map(rows, cols, center=False, **kw)
    r2, c2 = map_to_image(x, y, **kw)
    assert np.allclose(r2, rows) and np.allclose(c2, cols)
    # the lower-left corner is the origin whatever the yaw
    x, y = image_to_map(50, 0, center=False, **kw)
    assert (x, y) == pytest.approx((1.0, -2.0))
    # one pixel right of it lies along the rotated x axis
    x, y = image_to_map(50, 1, center=False, **kw)
    assert (x, y) == pytest.approx((1.0 + 0.1 * math.cos(0.7), -2.0 + 0.1 * math.sin(0.7)))


def test_grid_and_image_frames_agree():
    g = OccupancyGrid(np.zeros((40, 60), np.int8), 0.05, (-1.0, 2.0, 0.3))
    rows, cols = np.array([0, 5, 39]), np.array([0, 33, 59])
    x, y = g.cell_to_world(rows, cols)
    # grid row i is image row H-1-i
    xi, yi = image_to_map(g.height - 1 - rows, cols, resolution=0.05, height=40, origin=g.origin)
    assert np.allclose(x, xi) and np.allclose(y, yi)
    r, c = g.world_to_cell(x, y)
    assert (r == rows).all() and (c == cols).all()


def test_save_load_round_trip(tmp_path):
    data = np.full((30, 20), -1, np.int8)
    data[5:25, 3:17] = 0
    data[10, 4:9] = 100
    g = OccupancyGrid(data, 0.05, (-0.5, -0.75, 0.0))
    path = save_map(g, tmp_path / "m")
    mf = load_map(path)
    assert (mf.grid.data == data).all()
    assert mf.grid.origin == pytest.approx(g.origin)
    assert mf.image.shape == (30, 20) and mf.image[0, 0] == 205  # image top row = grid last row


@pytest.mark.parametrize("content,problem", [
    ("image: [1, 2", "malformed YAML"),
    ("- 1\n- 2\n", "must be a YAML mapping"),
    ("image: x.pgm\nresolution: 0.05\n", "missing required key 'origin'"),
    ("image: x.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "resolution: must be > 0"),
    ("image: x.pgm\nresolution: 0.05\norigin: [0, 0]\n", "origin: must be a list"),
    ("image: x.pgm\nresolution: .nan\norigin: [0, 0, 0]\n", "resolution: must be a finite number"),
    ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "mode: must be trinary"),
    ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.9\n", "thresholds"),
    ("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "does not exist"),
])
def test_malformed_map_yaml_names_the_problem(tmp_path, content, problem):
    p = tmp_path / "bad.yaml"
    p.write_text(content)
    with pytest.raises(MapError) as ei:
        load_map(p)
    assert problem in str(ei.value) and "bad.yaml" in str(ei.value)


def test_non_image_and_truncated_image(tmp_path):
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    (tmp_path / "m.pgm").write_bytes(b"this is not an image at all")
    with pytest.raises(MapError, match="not an image"):
        load_map(tmp_path / "m.yaml")
    (tmp_path / "m.pgm").write_bytes(b"P5\n100 100\n255\n" + b"\xfe" * 500)  # header promises 10000 bytes
    with pytest.raises(MapError, match="m.pgm"):
        load_map(tmp_path / "m.yaml")


def test_shipped_worlds_are_what_worldgen_makes():
    for name, fn in worldgen.WORLDS.items():
        mf = load_map(os.path.join(MAPS, name + ".yaml"))
        assert (mf.grid.data == fn().data).all(), name
    assert load_map(os.path.join(MAPS, "hospital_floor.yaml")).grid.shape == (2048, 2048)


def test_ray_casting_against_hand_computed_walls():
    g = load_map(os.path.join(MAPS, "seed_room.yaml")).grid
    rc = RayCaster(g, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    # from the start pose: right wall of the cabinet-free band at x = 4.5, left wall at x = -0.5,
    # bottom wall at y = -0.5; cell edges are exact at 0.05 m.
    r = rc.cast(0.0, 0.0, np.array([math.pi, -math.pi / 2]))
    assert r == pytest.approx([0.5, 0.5], abs=1e-9)
    r = rc.cast(0.0, 1.0, np.array([0.0]))  # towards the central obstacle face at x = 1.5
    assert r[0] == pytest.approx(1.5, abs=1e-9)
    r = rc.cast(0.0, 0.0, np.array([math.atan2(0.5, 0.5) + math.pi]))  # diagonal to the corner
    assert r[0] == pytest.approx(math.sqrt(0.5), abs=0.05)
    # a ray leaving the map returns inf; from inside an obstacle 0
    assert rc.cast(-1.55, -1.55, np.array([math.pi]))[0] == math.inf
    assert rc.cast(2.0, 1.5, np.array([0.0]))[0] == 0.0
