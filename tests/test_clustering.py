"""DBSCAN in JAX against scikit-learn, label for label, and cluster statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from sklearn.cluster import DBSCAN
from sklearn.datasets import make_blobs

from cavr_jax.clustering import cluster_stats, dbscan

N = 48  # one capacity for most tests, so the jitted function compiles once
_DBSCAN = jax.jit(dbscan)
_DBSCAN_BATCH = jax.jit(jax.vmap(dbscan))
_SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _ours(points, valid, eps, min_samples):
    return np.asarray(
        _DBSCAN(jnp.asarray(points, jnp.float32), jnp.asarray(valid), eps, min_samples)
    )


def _sklearn(points, valid, eps, min_samples):
    """Reference labels on the full buffer: -1 at invalid rows."""
    out = np.full(len(points), -1, np.int64)
    if valid.any():
        fit = DBSCAN(eps=eps, min_samples=min_samples).fit(points[valid].astype(np.float64))
        out[valid] = fit.labels_
    return out


def _grid_problem(seed):
    """Points on a 0.25 grid (many duplicates, shared borders), eps off the grid distances."""
    rng = np.random.default_rng(seed)
    dim = int(rng.integers(1, 4))
    pts = np.zeros((N, 3), np.float32)
    pts[:, :dim] = rng.integers(0, 7, (N, dim)) * 0.25
    valid = rng.random(N) < rng.uniform(0.3, 1.0)
    eps = float(rng.integers(1, 5) * 0.25 + 0.1)
    min_samples = int(rng.integers(1, 8))
    return pts, valid, eps, min_samples


def _margin(points, eps):
    """Smallest |d - eps| over all pairs (ties at eps are float-precision dependent)."""
    d = np.sqrt(((points[:, None].astype(np.float64) - points[None]) ** 2).sum(-1))
    return np.abs(d - eps).min()


@_SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_grid_points_equal_sklearn(seed):
    pts, valid, eps, ms = _grid_problem(seed)
    assume(_margin(pts, eps) > 1e-3)
    np.testing.assert_array_equal(_ours(pts, valid, eps, ms), _sklearn(pts, valid, eps, ms))


@_SETTINGS
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 1.5), st.integers(1, 6))
def test_continuous_points_equal_sklearn(seed, eps, ms):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(N, 3)).astype(np.float32)
    valid = rng.random(N) < 0.8
    assume(_margin(pts, eps) > 1e-5)
    np.testing.assert_array_equal(_ours(pts, valid, eps, ms), _sklearn(pts, valid, eps, ms))


def test_blobs_with_invalid_points_inside():
    """Invalid rows sit inside the blobs and must neither join nor bridge clusters."""
    pts, _ = make_blobs(n_samples=256, centers=5, n_features=3, cluster_std=0.6, random_state=3)
    rng = np.random.default_rng(0)
    junk = pts[rng.integers(0, 256, 44)] + rng.normal(scale=0.3, size=(44, 3))
    allp = np.concatenate([pts, junk]).astype(np.float32)
    order = rng.permutation(300)
    allp = allp[order]
    valid = order < 256
    ours = _ours(allp, valid, 0.5, 5)
    ref = _sklearn(allp, valid, 0.5, 5)
    np.testing.assert_array_equal(ours, ref)
    assert ours.max() >= 3  # several clusters really found
    assert (ours[~valid] == -1).all()


def test_all_invalid_and_all_noise():
    pts = np.random.default_rng(1).normal(size=(N, 3)).astype(np.float32)
    assert (_ours(pts, np.zeros(N, bool), 1.0, 1) == -1).all()
    valid = np.ones(N, bool)
    assert (_ours(pts, valid, 1e-3, 2) == -1).all()
    np.testing.assert_array_equal(_ours(pts, valid, 1e-3, 2), _sklearn(pts, valid, 1e-3, 2))


def test_one_cluster_and_min_samples_one():
    pts = np.random.default_rng(2).uniform(0, 0.1, (N, 3)).astype(np.float32)
    valid = np.ones(N, bool)
    assert (_ours(pts, valid, 1.0, 5) == 0).all()
    spread = np.random.default_rng(3).normal(size=(N, 3)).astype(np.float32) * 100
    # min_samples=1: every point is core, isolated points are singleton clusters 0..N-1.
    labels = _ours(spread, valid, 1e-3, 1)
    np.testing.assert_array_equal(labels, np.arange(N))


def test_duplicate_points_count_themselves():
    pts = np.zeros((N, 3), np.float32)
    valid = np.zeros(N, bool)
    valid[[3, 7, 20, 41]] = True
    # Four coincident points: core iff min_samples <= 4 (self included, distance 0 <= eps).
    assert (_ours(pts, valid, 0.01, 4)[valid] == 0).all()
    assert (_ours(pts, valid, 0.01, 5) == -1).all()
    np.testing.assert_array_equal(_ours(pts, valid, 0.01, 4), _sklearn(pts, valid, 0.01, 4))


def test_distance_equal_to_eps_is_a_neighbour():
    pts = np.zeros((N, 3), np.float32)
    pts[1, 0] = 1.0
    valid = np.zeros(N, bool)
    valid[:2] = True
    assert list(_ours(pts, valid, 1.0, 2)[:2]) == [0, 0]
    assert list(_ours(pts, valid, 0.999, 2)[:2]) == [-1, -1]
    np.testing.assert_array_equal(_ours(pts, valid, 1.0, 2), _sklearn(pts, valid, 1.0, 2))


_LINE = np.array([0.0, 0.05, 0.1, 0.15, 0.2, 0.7, 1.2, 1.25, 1.3, 1.35, 1.4, 2.5], np.float32)
_BORDER, _LONE = 5, 11  # index in _LINE of the shared border point and of an isolated point


@_SETTINGS
@given(st.permutations(list(range(N))))
def test_shared_border_point_goes_to_cluster_with_lowest_core_index(perm):
    """Cluster A = _LINE[:5], B = _LINE[6:11]; _LINE[5] is a border point of both."""
    slots = np.asarray(perm[: len(_LINE)])
    pts = np.full((N, 3), 50.0, np.float32)
    pts[slots, 0] = _LINE
    pts[slots, 1:] = 0.0
    valid = np.zeros(N, bool)
    valid[slots] = True
    labels = _ours(pts, valid, 0.52, 4)
    np.testing.assert_array_equal(labels, _sklearn(pts, valid, 0.52, 4))
    # Independent statement of the rule: clusters numbered by lowest core index, and the
    # border point joins the cluster whose lowest core index is smaller.
    low_a, low_b = slots[:5].min(), slots[6:11].min()
    first, second = (slice(0, 5), slice(6, 11)) if low_a < low_b else (slice(6, 11), slice(0, 5))
    assert (labels[slots[first]] == 0).all() and (labels[slots[second]] == 1).all()
    assert labels[slots[_BORDER]] == 0
    assert labels[slots[_LONE]] == -1


def test_vmap_over_eps_and_min_samples():
    rng = np.random.default_rng(5)
    batch = 6
    pts = rng.normal(size=(batch, N, 3)).astype(np.float32)
    pts[1] = pts[0]  # same points, different eps
    valid = rng.random((batch, N)) < 0.9
    valid[1] = valid[0]
    eps = np.array([0.3, 0.8, 0.5, 1.0, 0.6, 0.4], np.float32)
    ms = np.array([2, 2, 3, 4, 1, 3], np.int32)
    out = np.asarray(_DBSCAN_BATCH(pts, valid, eps, ms))
    for b in range(batch):
        np.testing.assert_array_equal(out[b], _sklearn(pts[b], valid[b], float(eps[b]), int(ms[b])))
    assert not np.array_equal(out[0], out[1])  # eps really differs per element


def test_cluster_stats_centroids_and_overflow():
    centers = np.array([[0, 0, 0], [5, 0, 0], [0, 5, 0], [0, 0, 5], [5, 5, 5]], np.float32)
    rng = np.random.default_rng(6)
    pts = np.concatenate([c + rng.uniform(-0.2, 0.2, (9, 3)) for c in centers])
    pts = np.concatenate([pts, [[20, 20, 20], [-20, 0, 0], [0, -20, 0]]]).astype(np.float32)
    valid = np.ones(N, bool)
    labels = _ours(pts, valid, 0.8, 3)
    np.testing.assert_array_equal(labels, _sklearn(pts, valid, 0.8, 3))
    assert labels.max() == 4 and (labels[-3:] == -1).all()
    for k, dropped in [(3, 2), (5, 0), (8, 0)]:
        stats = jax.jit(cluster_stats, static_argnums=2)(jnp.asarray(pts), jnp.asarray(labels), k)
        assert int(stats.dropped) == dropped
        m = min(k, 5)
        np.testing.assert_array_equal(np.asarray(stats.valid), np.arange(k) < m)
        for c in range(m):
            np.testing.assert_allclose(stats.centroid[c], pts[labels == c].mean(0), atol=1e-5)
            assert int(stats.count[c]) == (labels == c).sum()
        assert (np.asarray(stats.count)[m:] == 0).all()
        assert (np.asarray(stats.centroid)[m:] == 0).all()


def test_cluster_stats_all_noise():
    stats = cluster_stats(jnp.ones((N, 3)), jnp.full((N,), -1, jnp.int32), 4)
    assert int(stats.dropped) == 0 and not np.asarray(stats.valid).any()
    assert np.isfinite(np.asarray(stats.centroid)).all()


@pytest.mark.parametrize("n", [1, 2])
def test_tiny_capacity(n):
    pts = np.zeros((n, 2), np.float32)
    valid = np.ones(n, bool)
    np.testing.assert_array_equal(_ours(pts, valid, 0.5, 1), _sklearn(pts, valid, 0.5, 1))
