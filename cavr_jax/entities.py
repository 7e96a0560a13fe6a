"""Entities of the diff-cloud and their matching (step 3 of the method, ARCHITECTURE.md).

Each part of the diff-cloud (``changes.Part``) is clustered with DBSCAN (``eps`` and
``min_samples`` traced); the K largest clusters (static ``max_entities``; largest first, ties in
DBSCAN's label order) become entities with a centroid, a point count, ``vis`` = the mean visual
feature of their points and ``geo`` = the PointNet++ embedding of their points, resampled to the
encoder's ``num_points`` by farthest point sampling from a fixed start
(``pointnet2.resample_points`` with no key). Smaller clusters beyond K are counted in ``dropped``
(keeping the largest means stray little clusters cannot push an object out). With
``use_encoder=False`` ``geo`` is all zeros (``matching.cosine_matrix`` then gives 0, so ``both``
reduces to ``visual``).

:func:`match_entities` pairs moved with protruding entities by maximum weight
(``matching.matching_weights`` and ``matching.assign``): a matched pair is a rearrangement goal,
protruding = where the object is now, moved = where it belongs.

Everything is fixed-shape and works on one room; batch with ``jax.vmap``. Empty parts, all-noise
parts and one-sided changes give invalid entities (zeros) and unmatched rows, never NaN.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from cavr_jax import changes, clustering, matching, pointnet2

__all__ = [
    "Entities",
    "EntityConfig",
    "cloud_entities",
    "extract_entities",
    "match_entities",
    "part_entities",
]


@dataclasses.dataclass(frozen=True)
class EntityConfig:
    """Static configuration of entity extraction (hashable).

    Attributes:
      max_entities: K, entities kept per part.
      encoder: the PointNet++ network config (``num_points``, ``embed_dim``).
      use_encoder: compute ``geo`` with the encoder (needs params); False gives zeros.
    """

    max_entities: int = 16
    encoder: pointnet2.EncoderConfig = dataclasses.field(default_factory=pointnet2.EncoderConfig)
    use_encoder: bool = True

    def __post_init__(self):
        k = self.max_entities
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"max_entities must be a positive int, got {k!r}.")


class Entities(NamedTuple):
    """The entities of one part.

    Attributes:
      centroid: (K, 3) float32 mean point (zeros for empty slots).
      count: (K,) int32 points per entity.
      vis: (K, F) float32 mean visual feature (zeros for empty slots).
      geo: (K, E) float32 unit PointNet++ embedding (zeros for empty slots or no encoder).
      valid: (K,) bool, slot holds an entity.
      dropped: () int32 clusters beyond K, left out for lack of capacity.
      labels: (C,) int32 entity index of every buffer point (-1: noise, empty or dropped).
    """

    centroid: Array
    count: Array
    vis: Array
    geo: Array
    valid: Array
    dropped: Array
    labels: Array


def _largest_first(labels: Array, k: int) -> tuple[Array, Array]:
    """Renumbers DBSCAN clusters by size, largest first (ties: lower label), keeping K.

    Args:
      labels: (C,) int32 DBSCAN labels, -1 noise.
      k: static number kept.

    Returns:
      (C,) int32 entity index in [0, K) or -1 (noise or dropped), and () int32 clusters dropped.
    """
    n = labels.shape[0]
    seg = jnp.where(labels >= 0, labels, n)
    sizes = jax.ops.segment_sum(jnp.ones((n,), jnp.int32), seg, num_segments=n + 1)[:n]
    top = jnp.argsort(-sizes, stable=True)[: min(k, n)]
    kept = sizes[top] > 0
    rank = (
        jnp.full((n + 1,), -1, jnp.int32)
        .at[jnp.where(kept, top, n)]
        .set(jnp.arange(top.shape[0], dtype=jnp.int32), mode="drop")
    )
    rank = rank.at[n].set(-1)
    n_clusters = jnp.sum(sizes > 0, dtype=jnp.int32)
    return rank[seg], jnp.maximum(n_clusters - jnp.sum(kept, dtype=jnp.int32), 0)


def extract_entities(
    xyz: Array,
    feat: Array,
    valid: Array,
    eps: Array | float,
    min_samples: Array | int,
    cfg: EntityConfig,
    encoder_params: Any = None,
) -> Entities:
    """Clusters one point buffer into at most K entities with their features.

    Args:
      xyz: (C, 3) float32 points.
      feat: (C, F) float32 per-point visual features.
      valid: (C,) bool.
      eps: DBSCAN radius, metres (traced).
      min_samples: DBSCAN core-point count, itself included (traced).
      cfg: static configuration.
      encoder_params: PointNet++ parameters (required when ``cfg.use_encoder``).

    Returns:
      :class:`Entities`.
    """
    if cfg.use_encoder and encoder_params is None:
        raise ValueError("use_encoder=True needs encoder_params (init_encoder/load_encoder).")
    k = cfg.max_entities
    xyz = xyz.astype(jnp.float32)
    feat = feat.astype(jnp.float32)
    labels, dropped = _largest_first(clustering.dbscan(xyz, valid, eps, min_samples), k)
    stats = clustering.cluster_stats(jnp.concatenate([xyz, feat], axis=-1), labels, k)
    centroid, vis = stats.centroid[:, :3], stats.centroid[:, 3:]
    ok = stats.valid
    enc = cfg.encoder
    if cfg.use_encoder:
        masks = labels[None, :] == jnp.arange(k, dtype=jnp.int32)[:, None]  # (K, C)
        pts, pts_valid = jax.vmap(lambda m: pointnet2.resample_points(xyz, m, enc.num_points))(
            masks
        )
        geo = pointnet2.encode_batch(encoder_params, enc, pts, pts_valid)
        geo = jnp.where(ok[:, None] & jnp.isfinite(geo), geo, 0.0)
    else:
        geo = jnp.zeros((k, enc.embed_dim), jnp.float32)
    return Entities(
        centroid=jnp.where(ok[:, None], centroid, 0.0),
        count=stats.count,
        vis=jnp.where(ok[:, None], vis, 0.0),
        geo=geo.astype(jnp.float32),
        valid=ok,
        dropped=dropped,
        labels=labels,
    )


def part_entities(
    part: changes.Part,
    eps: Array | float,
    min_samples: Array | int,
    cfg: EntityConfig,
    encoder_params: Any = None,
) -> Entities:
    """:func:`extract_entities` on one diff-cloud part."""
    return extract_entities(part.xyz, part.feat, part.valid, eps, min_samples, cfg, encoder_params)


def cloud_entities(
    cloud: changes.DiffCloud,
    eps: Array | float,
    min_samples: Array | int,
    cfg: EntityConfig,
    encoder_params: Any = None,
) -> tuple[Entities, Entities]:
    """Entities of both parts: ``(moved, protruding)``."""
    return (
        part_entities(cloud.moved, eps, min_samples, cfg, encoder_params),
        part_entities(cloud.protruding, eps, min_samples, cfg, encoder_params),
    )


def match_entities(
    moved: Entities,
    protruding: Entities,
    mode: str = "both",
    method: str = "hungarian",
    min_weight: Array | float = -jnp.inf,
    allowed: Array | None = None,
    **opts,
) -> Array:
    """Maximum-weight matching of moved to protruding entities.

    Args:
      moved: the moved part's entities (rows).
      protruding: the protruding part's entities (columns).
      mode: static weight mode, ``uniform``, ``visual``, ``geometric`` or ``both``, or a traced
        int index into ``matching.MODES``.
      method: static, ``hungarian``, ``sinkhorn`` or ``auction``.
      min_weight: scalar (traced); pairs below it stay unmatched.
      allowed: optional (K_m, K_p) bool; pairs outside it are never matched (the category
        baseline allows only pairs with the same class label).
      **opts: static options of ``method`` (see ``matching.assign``).

    Returns:
      (K_m,) int32 protruding index of each moved entity, -1 when unmatched.
    """
    if isinstance(mode, str):
        w = matching.matching_weights(moved.geo, protruding.geo, moved.vis, protruding.vis, mode)
    else:
        w = matching.matching_weights_indexed(moved.geo, protruding.geo, moved.vis,
                                              protruding.vis, mode)
    if allowed is None:
        return matching.assign(w, moved.valid, protruding.valid, method, min_weight, **opts)
    # Forbidden pairs sit far below every allowed weight, so a maximum-weight assignment uses
    # one only where nothing else is left; those are then dropped.
    low = jnp.min(jnp.where(allowed, w, jnp.inf), initial=0.0) - 1e3
    r2c = matching.assign(jnp.where(allowed, w, low), moved.valid, protruding.valid, method,
                          min_weight, **opts)
    ok = allowed[jnp.arange(r2c.shape[0]), jnp.maximum(r2c, 0)]
    return jnp.where((r2c >= 0) & ok, r2c, -1)
