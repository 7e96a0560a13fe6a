"""DBSCAN in JAX, label-for-label equal to scikit-learn, and per-cluster statistics.

Scene change matching (ARCHITECTURE.md, "The method", step 3) clusters the moved and the
protruding parts of the diff-cloud into entities. Both functions work on one fixed-capacity
point buffer; batch them with ``jax.vmap``. ``eps`` and ``min_samples`` are traced values, so a
sweep over the DBSCAN radius is a ``vmap`` too.

scikit-learn's ``dbscan_inner`` visits points in index order and, from every core point not yet
labelled, expands a whole cluster before it goes on. Hence:

- the clusters are the connected components of the core graph (core points joined when within
  ``eps``), numbered 0, 1, 2, ... in the order of their lowest core-point index;
- a border point (not core, within ``eps`` of a core point) takes the label of the first cluster
  that reaches it, i.e. the adjacent cluster with the smallest lowest-core-point index;
- every other point is noise (-1).

Here the components come from min-label propagation with hooking and pointer jumping, iterated
in a ``lax.while_loop`` until a fixed point, which makes them exact (not approximate): at the
fixed point every core point holds the lowest core index of its component.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["ClusterStats", "cluster_stats", "dbscan", "neighbour_matrix"]


def neighbour_matrix(points: jax.Array, valid: jax.Array, eps: jax.Array) -> jax.Array:
    """Which pairs of valid points lie within ``eps`` of each other (distance <= eps).

    Args:
      points: (N, D) float coordinates.
      valid: (N,) bool, which rows of ``points`` are real points.
      eps: scalar radius (traced).

    Returns:
      (N, N) bool, symmetric, True on the diagonal for valid points, False for invalid ones.
    """
    pts = points.astype(jnp.float32)
    # Direct differences (not |x|^2 + |y|^2 - 2xy) so that duplicates are at distance 0 exactly.
    d2 = jnp.sum(jnp.square(pts[:, None, :] - pts[None, :, :]), axis=-1)
    eps = jnp.asarray(eps, jnp.float32)
    close = d2 <= eps * eps
    return close & valid[:, None] & valid[None, :]


def _core_components(adj: jax.Array, core: jax.Array) -> jax.Array:
    """Lowest core index of each core point's component of the core graph.

    Args:
      adj: (N, N) bool neighbour matrix.
      core: (N,) bool core-point mask.

    Returns:
      (N,) int32: for a core point the smallest index in its component, N for other points.
    """
    n = core.shape[0]
    big = jnp.int32(n)
    edge = adj & core[:, None] & core[None, :]
    init = jnp.where(core, jnp.arange(n, dtype=jnp.int32), big)

    def body(state):
        lab, _ = state
        # Propagate: smallest label among the neighbours (the diagonal keeps one's own).
        m = jnp.min(jnp.where(edge, lab[None, :], big), axis=1)
        new = jnp.minimum(lab, m)
        # Hook: the point a label names takes the smaller label too (index n is dropped).
        new = new.at[lab].min(m, mode="drop")
        # Pointer jumping (labels always name core points of the same component).
        new = jnp.where(core, new[jnp.minimum(new, big - 1)], big)
        new = jnp.where(core, jnp.minimum(new, new[jnp.minimum(new, big - 1)]), big)
        return new, jnp.any(new != lab)

    lab, _ = jax.lax.while_loop(lambda s: s[1], body, (init, jnp.asarray(True)))
    return lab


def dbscan(
    points: jax.Array, valid: jax.Array, eps: jax.Array, min_samples: jax.Array
) -> jax.Array:
    """DBSCAN labels, equal to ``sklearn.cluster.DBSCAN(eps, min_samples).fit(points[valid])``.

    Args:
      points: (N, D) float32 coordinates; N is the static capacity.
      valid: (N,) bool, which rows are real points (invalid rows are ignored entirely).
      eps: scalar neighbourhood radius (traced); neighbours are at distance <= eps.
      min_samples: scalar int (traced); a point is core when it has at least this many valid
        neighbours, itself included.

    Returns:
      (N,) int32 labels: 0, 1, 2, ... in order of each cluster's lowest core-point index, -1 for
      noise and for invalid points.
    """
    n = points.shape[0]
    valid = jnp.asarray(valid, bool)
    adj = neighbour_matrix(points, valid, eps)
    count = jnp.sum(adj, axis=1, dtype=jnp.int32)
    core = valid & (count >= jnp.asarray(min_samples, jnp.int32))

    root = _core_components(adj, core)
    # Border points: smallest root among adjacent core points (n when there is none).
    border_root = jnp.min(jnp.where(adj & core[None, :], root[None, :], n), axis=1)
    root = jnp.where(core, root, jnp.where(valid, border_root, n))

    is_root = core & (root == jnp.arange(n))
    rank = jnp.cumsum(is_root.astype(jnp.int32)) - 1
    labels = jnp.where(root < n, rank[jnp.minimum(root, n - 1)], -1)
    return labels.astype(jnp.int32)


class ClusterStats(NamedTuple):
    """Per-cluster statistics for the first K clusters.

    Attributes:
      centroid: (K, D) mean of each cluster's points (zeros for empty slots).
      count: (K,) int32 number of points per cluster.
      valid: (K,) bool, slot holds a cluster.
      dropped: () int32 clusters with label >= K, left out for lack of capacity.
    """

    centroid: jax.Array
    count: jax.Array
    valid: jax.Array
    dropped: jax.Array


def cluster_stats(points: jax.Array, labels: jax.Array, max_clusters: int) -> ClusterStats:
    """Centroid, size and validity of clusters 0..K-1, and how many clusters did not fit.

    Args:
      points: (N, D) float points (any features; every column is averaged).
      labels: (N,) int32 labels from :func:`dbscan` (-1 = noise / invalid).
      max_clusters: K, static capacity.

    Returns:
      :class:`ClusterStats` with centroid (K, D), count (K,), valid (K,) and dropped ().
    """
    k = int(max_clusters)
    labels = jnp.asarray(labels, jnp.int32)
    keep = (labels >= 0) & (labels < k)
    seg = jnp.where(keep, labels, k)
    pts = points.astype(jnp.float32)
    sums = jax.ops.segment_sum(jnp.where(keep[:, None], pts, 0.0), seg, num_segments=k + 1)[:k]
    count = jax.ops.segment_sum(keep.astype(jnp.int32), seg, num_segments=k + 1)[:k]
    centroid = sums / jnp.maximum(count, 1)[:, None].astype(jnp.float32)
    n_clusters = jnp.max(labels, initial=-1) + 1
    dropped = jnp.maximum(n_clusters - k, 0).astype(jnp.int32)
    return ClusterStats(centroid=centroid, count=count, valid=count > 0, dropped=dropped)
