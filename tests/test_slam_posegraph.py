"""The pose graph (amrd/slam/posegraph.py): a drifting loop closed by a true loop edge, a false
loop that cannot bend the map, the analytic Jacobian against finite differences, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from amrd.geometry import between, compose
from amrd.slam.posegraph import EDGE_LOOP, PoseGraph, _edge_errors, information_from_covariance, optimise

SIGMA_T = 0.03  # per odometry edge, m
SIGMA_R = 0.015  # rad


def square_loop(rng, laps: int = 1, side: int = 10):
    """True poses round a 10 m square, 1 m apart, and odometry measured with the noise its
    information says (so the dead-reckoned loop does not close, by a metre or more)."""
    truth = [(0.0, 0.0, 0.0)]
    for _lap in range(laps):
        for _side in range(4):
            for k in range(side):
                step = (1.0, 0.0, math.pi / 2 if k == side - 1 else 0.0)
                truth.append(compose(truth[-1], step))
    odom = []
    for a, b in zip(truth[:-1], truth[1:]):
        d = between(a, b)
        odom.append((d[0] + rng.normal(0, SIGMA_T), d[1] + rng.normal(0, SIGMA_T), d[2] + rng.normal(0, SIGMA_R)))
    return truth, odom


def build(truth, odom, loops):
    g = PoseGraph()
    pose = truth[0]
    g.add_node(pose)
    info = np.diag([1 / SIGMA_T ** 2, 1 / SIGMA_T ** 2, 1 / SIGMA_R ** 2])
    for k, d in enumerate(odom):
        pose = compose(pose, d)
        g.add_node(pose)
        g.add_edge(k, k + 1, d, info)
    for i, j, z in loops:
        g.add_edge(i, j, z, np.diag([1 / 0.05 ** 2, 1 / 0.05 ** 2, 1 / 0.01 ** 2]), kind=EDGE_LOOP)
    return g


def position_errors(poses, truth):
    t = np.asarray(truth)
    return np.hypot(poses[:, 0] - t[:, 0], poses[:, 1] - t[:, 1])


@pytest.mark.parametrize("backend", ["gtsam", "scipy"])
def test_a_true_loop_closes_the_drift(backend):
    rng = np.random.default_rng(1)
    truth, odom = square_loop(rng)
    n = len(truth)
    g = build(truth, odom, [(0, n - 1, between(truth[0], truth[-1]))])
    before = position_errors(g.arrays()[0], truth)
    res = g.optimise(backend=backend)
    after = position_errors(res.poses, truth)
    assert before[-1] > 1.0  # the dead-reckoned loop is open by more than a metre
    assert after[-1] < 0.1
    assert after.max() < 0.35 * before.max()
    assert res.rejected.size == 0
    assert res.cost_after < 0.05 * res.cost_before  # what is left is the odometry noise


def true_and_false_loops(truth):
    n = len(truth)
    true_loops = [(i, i + 40, between(truth[i], truth[i + 40])) for i in (0, 10, 20, 30)]
    true_loops.append((0, n - 1, between(truth[0], truth[-1])))
    # a corridor that looks alike 3 m on: the kind of false match a loop search can make
    false = (15, 65, compose(between(truth[15], truth[65]), (3.0, 0.5, 0.2)))
    return true_loops, false


@pytest.mark.parametrize("loss", ["linear", "huber", "cauchy"])
def test_one_false_loop_cannot_bend_the_map(loss):
    rng = np.random.default_rng(2)
    truth, odom = square_loop(rng, laps=2)
    true_loops, false = true_and_false_loops(truth)
    clean = build(truth, odom, true_loops).optimise(loss=loss).poses
    g = build(truth, odom, true_loops + [false])
    p, ij, z, L, kind = g.arrays()
    dead_reckoned = position_errors(p, truth).max()
    # without the consistency check least squares follows the false loop by a metre; a robust
    # loss on the loops, started from there, takes part (Huber: its pull is bounded, not gone)
    # or nearly all of it (Cauchy: redescending) back, since the true loops agree
    bent = optimise(p, ij, z, L, kind, loss=loss, reject_chi2=0.0).poses
    bend = np.hypot(*(bent[:, :2] - clean[:, :2]).T).max()
    assert bend > {"linear": 0.5, "huber": 0.05, "cauchy": 0.0}[loss]
    assert bend < {"linear": 2.0, "huber": 0.5, "cauchy": 0.05}[loss]
    res = g.optimise(loss=loss)
    assert list(res.rejected) == [len(odom) + len(true_loops)]  # the false edge, and only it
    assert np.hypot(*(res.poses[:, :2] - clean[:, :2]).T).max() < 0.01
    assert position_errors(res.poses, truth).max() < 0.5 * dead_reckoned


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    x = rng.normal(0, 2, (4, 3))
    ij = np.array([[0, 1], [1, 2], [3, 0], [2, 3]])
    z = rng.normal(0, 1, (4, 3))
    e0, c, s, dx, dy = _edge_errors(x, ij, z)
    # analytic d e / d x_i for edge 0 (rows: ex, ey, etheta)
    Ji = np.array([[-c[0], -s[0], -s[0] * dx[0] + c[0] * dy[0]],
                   [s[0], -c[0], -c[0] * dx[0] - s[0] * dy[0]],
                   [0, 0, -1]])
    h = 1e-6
    for k in range(3):
        xp = x.copy()
        xp[0, k] += h
        num = (_edge_errors(xp, ij, z)[0][0] - e0[0]) / h
        assert np.allclose(num, Ji[:, k], atol=1e-5)


def test_bad_input_is_named():
    g = PoseGraph()
    g.add_node((0, 0, 0))
    g.add_node((1, 0, 0))
    with pytest.raises(ValueError, match="positive definite"):
        g.add_edge(0, 1, (1, 0, 0), np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="two different existing nodes"):
        g.add_edge(0, 5, (1, 0, 0), np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        g.add_edge(0, 1, (math.nan, 0, 0), np.eye(3))
    for bad in (np.eye(2), np.full((3, 3), math.inf), 3.0, [[1, 0, 0], [0, 1], [0, 0, 1]], [["a", 0, 0], [0, 1, 0], [0, 0, 1]]):
        with pytest.raises(ValueError, match="3x3 and finite"):
            g.add_edge(0, 1, (1, 0, 0), bad)
    g.add_edge(0, 1, (1, 0, 0), [[4.0, 1.0, 0.0], [1.0, 4.0, 0.0], [0.0, 0.0, 9.0]])  # nested lists as well as arrays
    assert g.edges == 1 and g.arrays()[3].shape == (1, 3, 3)
    with pytest.raises(ValueError, match="three finite numbers"):
        g.add_node((0, math.inf, 0))


def test_information_from_a_degenerate_covariance_is_finite():
    info = information_from_covariance(np.diag([1e-12, 4.0, 0.0]))
    assert np.all(np.isfinite(info))
    np.linalg.cholesky(info)
    assert info[1, 1] == pytest.approx(1 / 4.0, rel=1e-3)


def test_edges_added_at_once_are_the_edges_added_one_by_one():
    """``add_edges`` (the loop closer's chain, one vectorised factorisation) stores what
    ``add_edge`` stores per edge, and names a bad edge among many."""
    rng = np.random.default_rng(0)
    one, many = PoseGraph(), PoseGraph()
    for g in (one, many):
        for k in range(6):
            g.add_node((float(k), 0.0, 0.0))
    infos = []
    for _ in range(5):
        a = rng.normal(size=(3, 3))
        infos.append(a @ a.T + 1e-3 * np.eye(3))
    z = rng.normal(size=(5, 3))
    for k in range(5):
        one.add_edge(k, k + 1, z[k], infos[k])
    many.add_edges([(k, k + 1) for k in range(5)], z, np.array(infos))
    for a, b in zip(one.arrays(), many.arrays()):
        assert np.array_equal(a, b)
    L = one.arrays()[3]
    assert np.allclose(np.einsum("mba,mbc->mac", L, L), np.array(infos))  # L^T per edge: info = L^T^T L^T
    bad = np.array(infos)
    bad[3] = np.diag([1.0, 2.0, -1.0])
    with pytest.raises(ValueError, match="positive definite.*-1.0"):
        many.add_edges([(k, k + 1) for k in range(5)], z, bad)
    with pytest.raises(ValueError, match="2 -> 2"):
        many.add_edges([(0, 1), (2, 2)], z[:2], np.array(infos[:2]))
    assert many.edges == 5
