"""Obstacle inflation: the seed's square boundary increase (§5.1) and the round default."""

import math
import os

import numpy as np
import pytest

from amrd.maps import load_map
from amrd.maps.distance import DistanceError, squared_distance_transform
from amrd.planning import (
    FREE,
    INFLATED,
    OBSTACLE,
    UNKNOWN,
    InflationError,
    classify_grid,
    classify_image,
    inflate,
)
from amrd.planning.inflation import inflate_with_margin, occupancy_threshold_pct

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def brute_classes(cls, mode, b=0, radius=0.0):
    out = cls.copy()
    src = np.argwhere((cls == OBSTACLE) | (cls == UNKNOWN))
    for r, c in np.argwhere(cls == FREE):
        if len(src) == 0:
            continue
        if mode == "seed_square":
            hit = np.any(np.maximum(abs(src[:, 0] - r), abs(src[:, 1] - c)) <= b)
        else:
            hit = np.any(np.hypot(src[:, 0] - r, src[:, 1] - c) <= radius + 1e-9)
        if hit:
            out[r, c] = INFLATED
    return out


def test_seed_byte_threshold_250_is_occupancy_196_percent():
    assert occupancy_threshold_pct(250) == pytest.approx(100 * 5 / 255)
    cls = classify_grid(np.array([[0, 1, 2, 50, 100, -1]], dtype=np.int8), free_threshold_byte=250, unknown_is_free=False)
    assert list(cls[0]) == [FREE, FREE, OBSTACLE, OBSTACLE, OBSTACLE, UNKNOWN]
    cls = classify_grid(np.array([[-1]], dtype=np.int8), free_threshold_byte=250, unknown_is_free=True)
    assert cls[0, 0] == FREE


def test_classify_image_uses_the_bytes_and_flips_to_the_grid_layout():
    img = np.array([[255, 250, 249], [205, 0, 254]], dtype=np.uint8)  # top row first
    cls = classify_image(img, free_threshold_byte=250, unknown_is_free=False, unknown_byte=205)
    # grid row 0 is the image's bottom row
    assert list(cls[0]) == [UNKNOWN, OBSTACLE, FREE]
    assert list(cls[1]) == [FREE, FREE, OBSTACLE]
    # without an unknown byte the seed's single threshold makes 205 an obstacle
    assert classify_image(img, free_threshold_byte=250, unknown_is_free=False)[0, 0] == OBSTACLE


@pytest.mark.parametrize("mode,size", [("seed_square", 0), ("seed_square", 1), ("seed_square", 2), ("seed_square", 5),
                                       ("round", 0.5), ("round", 1.0), ("round", 2.5), ("round", 6.0)])
def test_inflation_matches_brute_force(mode, size):
    rng = np.random.default_rng(int(size * 10))
    cls = np.where(rng.random((25, 31)) < 0.05, OBSTACLE, FREE).astype(np.uint8)
    cls[rng.random(cls.shape) < 0.02] = UNKNOWN  # unknown cells push the robot away too
    if mode == "seed_square":
        got, want = inflate(cls, mode=mode, boundary_cells=size), brute_classes(cls, mode, b=size)
    else:
        got, want = inflate(cls, mode=mode, radius_cells=size), brute_classes(cls, mode, radius=size)
    assert np.array_equal(got, want)


def test_square_boundary_is_a_2b_plus_1_square_around_one_obstacle():
    cls = np.zeros((21, 21), dtype=np.uint8)
    cls[10, 10] = OBSTACLE
    got = inflate(cls, mode="seed_square", boundary_cells=5)
    assert (got == INFLATED).sum() == 11 * 11 - 1
    assert got[5, 5] == INFLATED and got[4, 10] == FREE and got[15, 15] == INFLATED


@pytest.mark.parametrize("mode", ["round", "seed_square", "none"])
def test_inflation_with_margin_is_the_inflation_grown_by_the_margin(mode):
    rng = np.random.default_rng(11)
    cls = np.where(rng.random((40, 33)) < 0.03, OBSTACLE, FREE).astype(np.uint8)
    cls[rng.random(cls.shape) < 0.01] = UNKNOWN
    bare, grown = inflate_with_margin(cls, mode=mode, boundary_cells=2, radius_cells=2.5, margin_cells=1.5)
    assert np.array_equal(bare, inflate(cls, mode=mode, boundary_cells=2, radius_cells=2.5))
    assert np.array_equal(grown, inflate(cls, mode=mode, boundary_cells=4, radius_cells=4.0))
    if mode != "none":
        assert (grown == INFLATED).sum() > (bare == INFLATED).sum()
    assert inflate_with_margin(cls, mode=mode, boundary_cells=2, radius_cells=2.5)[1] is None  # no margin: no second layer
    with pytest.raises(InflationError, match="margin"):
        inflate_with_margin(cls, mode=mode, boundary_cells=2, radius_cells=2.5, margin_cells=-1.0)


def test_round_is_a_disc_and_smaller_than_the_square():
    cls = np.zeros((31, 31), dtype=np.uint8)
    cls[15, 15] = OBSTACLE
    r = inflate(cls, mode="round", radius_cells=6.0)
    s = inflate(cls, mode="seed_square", boundary_cells=6)
    assert r[15, 21] == INFLATED and r[21, 21] == FREE and s[21, 21] == INFLATED
    assert (r == INFLATED).sum() == sum(1 for i in range(-6, 7) for j in range(-6, 7) if 0 < i * i + j * j <= 36)


def test_distance_transform_exact_and_empty():
    rng = np.random.default_rng(1)
    src = rng.random((17, 23)) < 0.03
    d2 = squared_distance_transform(src)
    pts = np.argwhere(src)
    for r in range(17):
        for c in range(23):
            assert d2[r, c] == pytest.approx(np.min((pts[:, 0] - r) ** 2 + (pts[:, 1] - c) ** 2))
    assert np.all(np.isinf(squared_distance_transform(np.zeros((3, 4), dtype=bool))))


@pytest.mark.parametrize("max_cells", [0, 1, 3, 6])
def test_saturated_distance_transform_is_exact_up_to_the_cap_and_inf_beyond(max_cells):
    rng = np.random.default_rng(7 + max_cells)
    src = rng.random((29, 41)) < 0.01
    src[3, 5] = True
    pts = np.argwhere(src)
    rr, cc = np.mgrid[0:29, 0:41]
    brute = ((rr[..., None] - pts[:, 0]) ** 2 + (cc[..., None] - pts[:, 1]) ** 2).min(-1).astype(np.float64)
    want = np.where(brute <= max_cells * max_cells, brute, np.inf)
    got = squared_distance_transform(src, max_cells=max_cells)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, want)
    assert np.all(np.isinf(squared_distance_transform(np.zeros((4, 3), dtype=bool), max_cells=max_cells)))


@pytest.mark.parametrize("call,match", [
    (lambda: squared_distance_transform(np.zeros(5, dtype=bool)), "non-empty 2-D"),
    (lambda: squared_distance_transform(np.zeros((0, 4), dtype=bool)), "non-empty 2-D"),
    (lambda: squared_distance_transform(np.zeros((3, 3), dtype=np.float32)), "boolean"),
    (lambda: squared_distance_transform(np.zeros((3, 3), dtype=bool), max_cells=-1), "max_cells"),
    (lambda: squared_distance_transform(np.zeros((3, 3), dtype=bool), max_cells=2.5), "max_cells"),
])
def test_distance_transform_bad_inputs_name_the_problem(call, match):
    with pytest.raises(DistanceError, match=match):
        call()



def test_unknown_is_a_source_unless_configured_free():
    g = np.zeros((9, 9), dtype=np.int8)
    g[4, 4] = -1
    blocked = inflate(classify_grid(g, free_threshold_byte=250, unknown_is_free=False), mode="round", radius_cells=1.0)
    assert blocked[4, 4] == UNKNOWN and blocked[4, 5] == INFLATED
    free = inflate(classify_grid(g, free_threshold_byte=250, unknown_is_free=True), mode="round", radius_cells=1.0)
    assert np.all(free == FREE)


def test_seed_room_boundary_increase_keeps_the_start_free_and_closes_the_obstacle():
    mf = load_map(os.path.join(REPO, "etc", "maps", "seed_room.yaml"))
    cls = inflate(classify_image(mf.image, free_threshold_byte=250, unknown_is_free=False, unknown_byte=205), mode="seed_square", boundary_cells=5)
    g = mf.grid
    r, c = g.world_to_cell(0.0, 0.0)
    assert cls[int(r), int(c)] == FREE
    r, c = g.world_to_cell(2.1, 1.55)  # the central obstacle x [1.5, 2.7], y [0.9, 2.2]
    assert cls[int(r), int(c)] == OBSTACLE
    r, c = g.world_to_cell(1.5 - 0.15, 1.55)  # 3 cells left of it: the boundary
    assert cls[int(r), int(c)] == INFLATED


@pytest.mark.parametrize("call,match", [
    (lambda: classify_grid(np.zeros((3, 3), dtype=np.int16), free_threshold_byte=250, unknown_is_free=False), "int8"),
    (lambda: classify_grid(np.zeros(3, dtype=np.int8), free_threshold_byte=250, unknown_is_free=False), "2-D"),
    (lambda: classify_image(np.zeros((2, 2), dtype=np.float32), free_threshold_byte=250, unknown_is_free=False), "uint8"),
    (lambda: classify_grid(np.zeros((2, 2), dtype=np.int8), free_threshold_byte=300, unknown_is_free=False), "0..255"),
    (lambda: inflate(np.zeros((2, 2), dtype=np.uint8), mode="square"), "mode"),
    (lambda: inflate(np.zeros((2, 2), dtype=np.uint8), mode="round"), "needs radius_cells"),
    (lambda: inflate(np.zeros((2, 2), dtype=np.uint8), mode="seed_square", radius_cells=1.0), "needs boundary_cells"),
    (lambda: inflate(np.zeros((2, 2), dtype=np.uint8), mode="seed_square", boundary_cells=-1), "boundary_cells"),
    (lambda: inflate(np.zeros((2, 2), dtype=np.uint8), mode="round", radius_cells=math.nan), "radius"),
    (lambda: inflate(np.full((2, 2), 7, dtype=np.uint8), mode="round", radius_cells=1.0), "0..3"),
])
def test_bad_inputs_name_the_problem(call, match):
    with pytest.raises(InflationError, match=match):
        call()
