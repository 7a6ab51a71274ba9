"""The branch-and-bound loop search (amrd/slam/loopsearch.py): the same pose and score as an
exhaustive search of the same window, and a scan found where it was taken in a ray-cast room."""

from __future__ import annotations

import math

import numpy as np

from amrd.slam import loopsearch


def exhaustive(value, origin, res, pts, center, n_lin, n_ang, step, weight=None):
    w = np.ones(len(pts)) if weight is None else np.asarray(weight, dtype=float)
    best = (-1.0, None)
    for a in range(-n_ang, n_ang + 1):
        th = center[2] + a * step
        c, s = math.cos(th), math.sin(th)
        col = np.floor((center[0] + c * pts[:, 0] - s * pts[:, 1] - origin[0]) / res).astype(int)
        row = np.floor((center[1] + s * pts[:, 0] + c * pts[:, 1] - origin[1]) / res).astype(int)
        for dr in range(-n_lin, n_lin + 1):
            for dc in range(-n_lin, n_lin + 1):
                r, cc = row + dr, col + dc
                ok = (r >= 0) & (cc >= 0) & (r < value.shape[0]) & (cc < value.shape[1])
                sc = float((w * np.where(ok, value[np.clip(r, 0, value.shape[0] - 1), np.clip(cc, 0, value.shape[1] - 1)], 0.0)).sum()) / w.sum()
                if sc > best[0] + 1e-12:
                    best = (sc, (dc, dr, a))
    return best


def test_branch_and_bound_is_exact():
    rng = np.random.default_rng(0)
    res = 0.1
    for trial in range(4):
        value = (rng.uniform(size=(60, 70)) ** 4).astype(np.float32)
        pts = rng.uniform(-2.0, 2.0, (25, 2))
        center = (3.0 + rng.uniform(), 3.0 + rng.uniform(), rng.uniform(-1, 1))
        depth = 1 + trial  # 1 .. 4 heights, including a stack of the grid alone
        stack = loopsearch.build_stack(value, depth)
        step = 0.05
        n_lin, n_ang = 7, 2
        out = np.zeros(5)
        loopsearch.branch_and_bound(stack, 0.0, 0.0, res, pts, np.ones(len(pts), np.int64), len(pts), np.array(center), n_lin, n_ang, step, 0.0, out)
        sc, (dc, dr, a) = exhaustive(value, (0.0, 0.0), res, pts, center, n_lin, n_ang, step)
        assert out[3] == np.float32(sc) or abs(out[3] - sc) < 1e-6
        assert abs(out[0] - (center[0] + dc * res)) < 1e-9 and abs(out[1] - (center[1] + dr * res)) < 1e-9
        assert abs(math.remainder(out[2] - (center[2] + a * step), 2 * math.pi)) < 1e-9


def test_a_score_stopped_once_it_cannot_win_keeps_the_search_exact():
    """With a high bound to beat, most nodes' scores stop early (fewer endpoints looked up than
    nodes x endpoints) and the result is still the exhaustive search's, the score and the pose."""
    rng = np.random.default_rng(5)
    res = 0.1
    value = np.zeros((80, 80), dtype=np.float32)
    value[10:70, 20] = value[10:70, 60] = value[15, 10:70] = 1.0  # a room: a unique fit
    value += (rng.uniform(size=value.shape) ** 6).astype(np.float32) * 0.3
    ang = rng.uniform(-math.pi, math.pi, 300)
    pts = np.c_[1.8 * np.cos(ang), 1.8 * np.sin(ang)]
    center = (4.0, 4.0, 0.1)
    n_lin, n_ang, step = 10, 3, 0.03
    stack = loopsearch.build_stack(value, 4)
    sc, (dc, dr, a) = exhaustive(value, (0.0, 0.0), res, pts, center, n_lin, n_ang, step)
    for min_score in (0.0, 0.05, 0.8 * sc):
        out = np.zeros(6)
        loopsearch.branch_and_bound(stack, 0.0, 0.0, res, pts, np.ones(len(pts), np.int64), len(pts), np.array(center), n_lin, n_ang, step, min_score, out)
        assert abs(out[3] - sc) < 1e-6, (min_score, out, sc)
        assert abs(out[0] - (center[0] + dc * res)) < 1e-9 and abs(out[1] - (center[1] + dr * res)) < 1e-9
        assert abs(math.remainder(out[2] - (center[2] + a * step), 2 * math.pi)) < 1e-9
        assert out[5] < out[4] * len(pts), out  # some scores stopped early
    out = np.zeros(6)
    loopsearch.branch_and_bound(stack, 0.0, 0.0, res, pts, np.ones(len(pts), np.int64), len(pts), np.array(center), n_lin, n_ang, step, 1.1 * sc, out)
    assert out[3] == -1.0  # nothing beats a bound over the best


def test_max_pool_stack_bounds_every_block():
    rng = np.random.default_rng(1)
    v = rng.uniform(size=(9, 11)).astype(np.float32)
    st = loopsearch.build_stack(v, 3)
    pad = loopsearch.stack_padding(3)
    for h in range(3):
        w = 1 << h
        for r in range(-pad, 9):
            for c in range(-pad, 11):
                blk = v[max(r, 0):max(r + w, 0), max(c, 0):max(c + w, 0)]
                assert st[h, r + pad, c + pad] == (blk.max() if blk.size else 0.0)


def test_min_score_not_reached_reports_nothing():
    st = loopsearch.build_stack(np.zeros((20, 20), dtype=np.float32), 3)
    pose, score, _n, _lookups = loopsearch.search(st, (0.0, 0.0), 0.1, np.array([[0.3, 0.0], [0.0, 0.3]]), (1.0, 1.0, 0.0), 0.5, 0.1, 0.5)
    assert score == -1.0 and pose == (1.0, 1.0, 0.0)


def test_pack_submap_matches_numpy_and_clears_only_the_box():
    rng = np.random.default_rng(3)
    n = 64
    lo = rng.normal(size=(n, n)).astype(np.float32)
    value = rng.uniform(size=(n, n)).astype(np.float32)
    value[0, :6] = np.float32(0.5 / 255.0) * np.arange(1, 7)  # products at .5: numpy rounds half to even
    marks = rng.integers(1, 9, (n, n)).astype(np.int32)
    hit = rng.uniform(-0.7, 0.7, (n, n, 3)).astype(np.float32)
    hit[1, :6, 0] = (np.arange(6) + 0.5) / 254.0
    r0, r1, c0, c1 = 0, 40, 2, 50
    want_v = np.rint(value[r0:r1, c0:c1] * 255.0).astype(np.uint8)
    want_h = np.rint(np.clip(hit[r0:r1, c0:c1, :2], -0.5, 0.5) * 254.0).astype(np.int8)
    outside = (value[r1:].copy(), hit[:, :c0].copy(), marks[r1:].copy(), lo[:, c1:].copy())
    got_v = np.empty((r1 - r0, c1 - c0), np.uint8)
    got_h = np.empty((r1 - r0, c1 - c0, 2), np.int8)
    marks_before = marks.copy()
    loopsearch.pack_submap(lo, value, marks, hit, r0, r1, c0, c1, got_v, got_h)
    assert np.array_equal(got_v, want_v) and np.array_equal(got_h, want_h)
    for a in (lo, value, hit):
        assert not a[r0:r1, c0:c1].any()
    assert np.array_equal(marks, marks_before)  # the scan marks only grow: an old mark never counts as a new scan's
    assert all(np.array_equal(a, b) for a, b in zip(outside, (value[r1:], hit[:, :c0], marks[r1:], lo[:, c1:])))


def test_unpack_submap_is_numpys_unpacking_bit_for_bit():
    from amrd.slam.loopclosure import Submap

    rng = np.random.default_rng(5)
    u8 = rng.integers(0, 256, (37, 53), dtype=np.uint8)
    i8 = rng.integers(-127, 128, (37, 53, 2), dtype=np.int8)
    value, hit = Submap(0, 0, (0.0, 0.0, 0.0), value_u8=u8, hit_i8=i8).unpacked()
    want_h = np.zeros((37, 53, 3), np.float32)
    want_h[:, :, :2] = i8.astype(np.float32) * np.float32(1.0 / 254.0)
    assert value.dtype == hit.dtype == np.float32
    assert np.array_equal(value, u8.astype(np.float32) * np.float32(1.0 / 255.0)) and np.array_equal(hit, want_h)


def test_prediction_as_first_bound_keeps_it_when_nothing_beats_it():
    value = np.zeros((40, 40), dtype=np.float32)
    value[20, 5:35] = 1.0  # one wall: every pose along it scores the same
    pts = np.array([[x, 0.0] for x in np.linspace(-0.5, 0.5, 11)])
    stack = loopsearch.build_stack(value, 4)
    center = np.array([2.0, 2.05, 0.0])  # on the wall: the best score, as is any shift along it
    out = np.zeros(5)
    loopsearch.branch_and_bound(stack, 0.0, 0.0, 0.1, pts, np.ones(len(pts), np.int64), len(pts), center, 8, 2, 0.05, 0.1, out)
    assert out[3] == 1.0 and tuple(out[:3]) == (2.0, 2.05, 0.0), out


def test_draw_scan_is_update_map_on_the_endpoints_in_range_and_grows_the_box():
    from amrd.slam import kernels

    rng = np.random.default_rng(4)
    n, res = 200, 0.05
    a = np.linspace(-math.pi, math.pi, 90, endpoint=False)
    r = rng.uniform(0.5, 6.0, a.shape)
    pts = np.column_stack([r * np.cos(a), r * np.sin(a)])
    pose = np.array([5.0, 4.5, 0.4])
    grids = [np.zeros((n, n), np.float32), np.zeros((n, n), np.float32), np.zeros((n, n), np.int32), np.zeros((n, n, 3), np.float32)]
    want = [g.copy() for g in grids]
    bbox = np.array([1 << 30, -1, 1 << 30, -1], dtype=np.int64)
    m = loopsearch.draw_scan(*grids, 1, 2, 0.0, 0.0, res, pose, 0.1, 0.0, pts, len(pts), 4.0, -0.4, 0.8, -5.0, 5.0,
                             np.empty((len(pts), 2)), bbox)
    near = np.ascontiguousarray(pts[np.hypot(pts[:, 0] - 0.1, pts[:, 1]) <= 4.0])
    kernels.update_map(*want, True, 1, 2, 0.0, 0.0, res, pose, 0.1, 0.0, near, len(near), -0.4, 0.8, -5.0, 5.0)
    assert m == len(near) and 0 < m < len(pts)
    assert all(np.array_equal(g, w) for g, w in zip(grids, want))
    touched = np.argwhere(grids[2] > 0)  # every cell a ray reached lies in the box
    assert bbox[0] <= touched[:, 0].min() and touched[:, 0].max() < bbox[1]
    assert bbox[2] <= touched[:, 1].min() and touched[:, 1].max() < bbox[3]


def test_angular_step_takes_numpys_quantile_of_the_ranges():
    """The step moves an endpoint at the 0.9 quantile of the ranges by one cell (numpy's linear
    quantile, from a partition), and is bounded for a scan of one point or none."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 180, 1081):
        pts = rng.normal(scale=4.0, size=(n, 2))
        d = max(float(np.quantile(np.hypot(pts[:, 0], pts[:, 1]), 0.9)), 0.05)
        want = math.acos(1.0 - 0.05 ** 2 / (2.0 * d * d))
        assert math.isclose(loopsearch.angular_step(pts, 0.05), want, rel_tol=1e-12)
    assert math.isclose(loopsearch.angular_step(np.zeros((0, 2)), 0.05), math.acos(1.0 - 0.05 ** 2 / 2.0))


def test_voxel_filter_keeps_the_first_endpoint_of_each_square_weighted_by_its_count():
    pts = np.array([[0.01, 0.01], [0.5, 0.5], [0.05, 0.08], [-0.01, 0.02], [0.52, 0.44], [0.09, 0.09]])
    kept, weight = loopsearch.voxel_filter(pts, 0.1)
    # squares: (0, 0) holds 0, 2, 5; (5, 5) holds 1; (4, 5) holds 4; (-1, 0) holds 3
    assert kept.tolist() == [[0.01, 0.01], [0.5, 0.5], [-0.01, 0.02], [0.52, 0.44]]
    assert weight.tolist() == [3, 1, 1, 1] and weight.dtype == np.int64
    every, ones = loopsearch.voxel_filter(pts, 0.0)
    assert np.array_equal(every, pts) and ones.tolist() == [1] * len(pts)


def test_weighted_branch_and_bound_is_the_exhaustive_weighted_search():
    rng = np.random.default_rng(7)
    res = 0.1
    value = (rng.uniform(size=(50, 60)) ** 3).astype(np.float32)
    pts = rng.uniform(-1.5, 1.5, (30, 2))
    weight = rng.integers(1, 6, len(pts)).astype(np.int64)
    center = (2.7, 2.4, 0.3)
    n_lin, n_ang, step = 6, 2, 0.04
    sc, (dc, dr, a) = exhaustive(value, (0.0, 0.0), res, pts, center, n_lin, n_ang, step, weight)
    sc1, _ = exhaustive(value, (0.0, 0.0), res, pts, center, n_lin, n_ang, step)[0], None
    assert abs(sc - sc1) > 1e-4  # the weights change the score: the test can tell them apart
    for depth in (1, 3, 4):
        out = np.zeros(6)
        loopsearch.branch_and_bound(loopsearch.build_stack(value, depth), 0.0, 0.0, res, pts, weight, len(pts), np.array(center),
                                    n_lin, n_ang, step, 0.2, out)
        assert abs(out[3] - sc) < 1e-6, (depth, out, sc)
        assert abs(out[0] - (center[0] + dc * res)) < 1e-9 and abs(out[1] - (center[1] + dr * res)) < 1e-9
        assert abs(math.remainder(out[2] - (center[2] + a * step), 2 * math.pi)) < 1e-9
