"""The diff-cloud: scene change detection between aligned walkthrough and unshuffle frames.

Step 2 of the method (ARCHITECTURE.md). For a pair of frames taken from the same pose, both depth
frames are back-projected (``geometry.depth_to_world``) and compared pixel by pixel along the
shared ray:

- unshuffle depth > walkthrough depth + threshold: the surface moved away, something was removed;
  the WALKTHROUGH point joins the ``moved`` part (where an object belongs);
- unshuffle depth < walkthrough depth - threshold: something came closer, it was added; the
  UNSHUFFLE point joins the ``protruding`` part (where an object is now).

A pixel counts only when both depths are real returns (a miss, ``depth >= max_range``, never
counts) and, by default, when its point lies above ``floor_margin`` (floor-level points are
dropped as noise; ``floor_margin=-inf`` keeps them). Each point carries ``(x, y, z)`` and the
visual feature of its pixel (``features.pixel_features``).

Each part is a bounded buffer of ``capacity`` points, filled in arrival order, with voxel
de-duplication: a point whose voxel (``voxel_index``, ``floor(xyz / voxel_size)``) is already in the part is
ignored, so the first point seen of each voxel is kept. Voxels are found through a sort-free
open-addressing hash table (linear probing, ``table_size >= 2 * capacity`` entries, each a buffer
slot or -1) that all pixels of a frame probe in parallel for a fixed number of rounds. Points of a
new voxel that find the buffer full are counted in ``overflow``; points still unresolved after
the last probing round are counted in ``probe_overflow``. Nothing is dropped silently: for every
candidate pixel, either its voxel is in the part or it was counted.

Everything works on one room with static shapes; batch with ``jax.vmap``. The change threshold
is traced, so a threshold sweep is a ``vmap`` too.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from cavr_jax import features as features_lib
from cavr_jax import geometry

__all__ = [
    "DiffCloud",
    "DiffCloudConfig",
    "Part",
    "change_masks",
    "empty_diff_cloud",
    "empty_part",
    "insert_points",
    "memory_bytes",
    "poses_aligned",
    "scan_diff_cloud",
    "update_diff_cloud",
    "voxel_index",
]


@dataclasses.dataclass(frozen=True)
class DiffCloudConfig:
    """Static capacities of the diff-cloud (hashable, a jit static argument).

    Attributes:
      capacity: C, points per part.
      voxel_size: de-duplication voxel edge (metres).
      feat_dim: F, visual feature dimension per point.
      floor_margin: points with z below this (metres) are ignored; ``-inf`` keeps all.
      probes: rounds of parallel hash probing per frame.
      table_factor: hash table entries per buffer slot (rounded up to a power of two).
      insert_chunk: masked points of a frame that probe the table at once
        (`insert_points`' chunk).
    """

    capacity: int = 4096
    voxel_size: float = 0.02
    feat_dim: int = 32
    floor_margin: float = 0.01
    probes: int = 24
    table_factor: int = 2
    insert_chunk: int = 256

    def __post_init__(self):
        for name in ("capacity", "feat_dim", "probes", "table_factor", "insert_chunk"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}.")
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size!r}.")

    @property
    def table_size(self) -> int:
        """T, hash table entries: the power of two >= table_factor * capacity."""
        return 1 << max(int(self.table_factor * self.capacity - 1).bit_length(), 1)


class Part(NamedTuple):
    """One part (moved or protruding) of the diff-cloud.

    Attributes:
      xyz: (C, 3) float32 world points (zeros in empty slots).
      feat: (C, F) float32 visual features.
      valid: (C,) bool, slot holds a point (slots fill in order: ``arange(C) < count``).
      voxel: (C, 3) int32 voxel index of each slot.
      table: (T,) int32 hash table, buffer slot or -1.
      count: () int32 points stored.
      overflow: () int32 points of a new voxel that found the buffer full.
      probe_overflow: () int32 points still unresolved after the last probing round.
    """

    xyz: Array
    feat: Array
    valid: Array
    voxel: Array
    table: Array
    count: Array
    overflow: Array
    probe_overflow: Array


class DiffCloud(NamedTuple):
    """The two parts: ``moved`` (walkthrough points) and ``protruding`` (unshuffle points)."""

    moved: Part
    protruding: Part


def empty_part(cfg: DiffCloudConfig) -> Part:
    """An empty part of ``cfg``'s capacity."""
    c, zero = cfg.capacity, jnp.zeros((), jnp.int32)
    return Part(
        xyz=jnp.zeros((c, 3), jnp.float32),
        feat=jnp.zeros((c, cfg.feat_dim), jnp.float32),
        valid=jnp.zeros((c,), bool),
        voxel=jnp.zeros((c, 3), jnp.int32),
        table=jnp.full((cfg.table_size,), -1, jnp.int32),
        count=zero,
        overflow=zero,
        probe_overflow=zero,
    )


def empty_diff_cloud(cfg: DiffCloudConfig) -> DiffCloud:
    """An empty diff-cloud (one room; ``jax.vmap`` over a dummy axis or tile for a batch)."""
    return DiffCloud(moved=empty_part(cfg), protruding=empty_part(cfg))


def memory_bytes(cfg: DiffCloudConfig) -> int:
    """Bytes of one room's diff-cloud state: ``2 * (C * (25 + 4 F) + 4 T + 12)``.

    Per part: xyz 12 C, feat 4 F C, valid C, voxel 12 C, table 4 T, three int32 counters.
    """
    c, f, t = cfg.capacity, cfg.feat_dim, cfg.table_size
    return 2 * (c * (12 + 4 * f + 1 + 12) + 4 * t + 3 * 4)


def voxel_index(xyz: Array, voxel_size: float | Array) -> Array:
    """Integer voxel of each point, ``floor(xyz * (1 / voxel_size))`` in float32: (..., 3) int32.

    A multiplication by the float32 reciprocal (not a division, which compilers may rewrite),
    so that the key is bit-for-bit reproducible, also in NumPy.
    """
    inv = jnp.float32(1.0) / jnp.asarray(voxel_size, jnp.float32)
    return jnp.floor(xyz.astype(jnp.float32) * inv).astype(jnp.int32)


def _hash(voxel: Array, table_size: int) -> Array:
    """Table position of each voxel (N, 3) int32: spatial hash + murmur3 finaliser, mod T."""
    v = voxel.astype(jnp.uint32)
    h = (
        (v[:, 0] * jnp.uint32(73856093))
        ^ (v[:, 1] * jnp.uint32(19349663))
        ^ (v[:, 2] * jnp.uint32(83492791))
    )
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    h = h ^ (h >> 16)
    return (h & jnp.uint32(table_size - 1)).astype(jnp.int32)


def _probe_rounds(table, voxel, count, over, key, pending, probes: int):
    """`probes` rounds of parallel probing for the M points `key` (M, 3) whose `pending` is
    set, in their order (the lowest index wins a claim): (pending, slot_of, voxel, table,
    count, over) after the last round; `slot_of` is each point's new buffer slot or -1."""
    m, c, t = key.shape[0], voxel.shape[0], table.shape[0]
    idx = jnp.arange(m, dtype=jnp.int32)

    def body(_, st):
        pos, pending, slot_of, voxel, table, count, over = st
        s = table[pos]
        occupied = s >= 0
        same = occupied & jnp.all(voxel[jnp.maximum(s, 0)] == key, axis=-1)
        at_empty = pending & ~occupied
        # A new voxel (an empty entry ends its probe chain) with the buffer already full.
        full_drop = at_empty & (count >= c)
        claim_mask = at_empty & ~full_drop
        # Claims go into the table itself, coded below -1 (``idx - m - 1``) so that a scatter-min
        # over the empty (-1) entries keeps the lowest claimant: no table-sized scratch array.
        table = table.at[jnp.where(claim_mask, pos, t)].min(idx - (m + 1), mode="drop")
        champ = table[pos] + (m + 1)
        winner = claim_mask & (champ == idx)
        slot = count + jnp.cumsum(winner.astype(jnp.int32)) - 1
        fits = winner & (slot < c)
        champ_fits = fits[jnp.minimum(champ, m - 1)]
        mate = claim_mask & ~winner & jnp.all(key[jnp.minimum(champ, m - 1)] == key, axis=-1)
        dropped = full_drop | (winner & ~fits) | (mate & ~champ_fits)
        # Each claimed entry has one winner: it takes its slot, or stays empty if it did not fit.
        table = table.at[jnp.where(winner, pos, t)].set(jnp.where(fits, slot, -1), mode="drop")
        voxel = voxel.at[jnp.where(fits, slot, c)].set(key, mode="drop")
        slot_of = jnp.where(fits, slot, slot_of)
        resolved = (pending & same) | fits | mate | dropped
        advance = pending & occupied & ~same
        pos = jnp.where(advance, (pos + 1) & (t - 1), pos)
        count = count + jnp.sum(fits, dtype=jnp.int32)
        over = over + jnp.sum(dropped, dtype=jnp.int32)
        return pos, pending & ~resolved, slot_of, voxel, table, count, over

    st0 = (_hash(key, t), pending, jnp.full((m,), -1, jnp.int32), voxel, table, count, over)
    _, pending, slot_of, voxel, table, count, over = jax.lax.fori_loop(0, probes, body, st0)
    return pending, slot_of, voxel, table, count, over


def insert_points(
    part: Part, xyz: Array, feat: Array, mask: Array, voxel_size: float, probes: int,
    chunk: int = DiffCloudConfig.insert_chunk,
) -> Part:
    """Adds the masked points to a part, one per new voxel, counting what does not fit.

    The masked points are taken in index order, `chunk` at a time (a frame's changed pixels
    are few: at most 113 of 1,024 in the first 8 full-preset `roomr` test episodes), and each
    chunk's points probe the table in parallel. Points of one voxel move through the table
    together; at an empty entry the lowest-index claimant wins and takes the next free buffer
    slot (slots of one round go in index order), its same-voxel mates become duplicates, other
    claimants probe on. So the kept point of each voxel is its first (lowest-index) point. A
    frame with no masked point costs no probing; one with at most `chunk` gives what probing
    all N points at once gives, bit for bit; with more, the later chunks' new voxels take
    their slots after the earlier chunks' (the same points are kept until the buffer is full).

    Args:
      part: the part to extend.
      xyz: (N, 3) float32 candidate points.
      feat: (N, F) float32 their features.
      mask: (N,) bool, which candidates to add.
      voxel_size: voxel edge (static or traced).
      probes: static number of probing rounds.
      chunk: static number of masked points that probe at once.

    Returns:
      The updated part.
    """
    n, c = xyz.shape[0], part.xyz.shape[0]
    k = max(1, min(int(chunk), n))
    xyz = jnp.asarray(xyz, jnp.float32)
    feat = jnp.asarray(feat, jnp.float32)
    key_all = voxel_index(xyz, voxel_size)
    mask = jnp.asarray(mask, bool)
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1
    total = jnp.sum(mask, dtype=jnp.int32)

    def one_chunk(st):
        lo, pxyz, pfeat, voxel, table, count, over, unresolved = st
        take = mask & (rank >= lo) & (rank < lo + k)
        sel = jnp.full((k,), n, jnp.int32).at[jnp.where(take, rank - lo, k)].set(
            jnp.arange(n, dtype=jnp.int32), mode="drop")
        got = jnp.minimum(sel, n - 1)
        pending, slot_of, voxel, table, count, over = _probe_rounds(
            table, voxel, count, over, key_all[got], sel < n, probes)
        where = jnp.where(slot_of >= 0, slot_of, c)
        pxyz = pxyz.at[where].set(xyz[got], mode="drop")
        pfeat = pfeat.at[where].set(feat[got], mode="drop")
        unresolved = unresolved + jnp.sum(pending, dtype=jnp.int32)
        return lo + k, pxyz, pfeat, voxel, table, count, over, unresolved

    st0 = (jnp.zeros((), jnp.int32), part.xyz, part.feat, part.voxel, part.table, part.count,
           part.overflow, part.probe_overflow)
    _, pxyz, pfeat, voxel, table, count, over, unresolved = jax.lax.while_loop(
        lambda st: st[0] < total, one_chunk, st0)
    return Part(
        xyz=pxyz,
        feat=pfeat,
        valid=jnp.arange(c) < count,
        voxel=voxel,
        table=table,
        count=count,
        overflow=over,
        probe_overflow=unresolved,
    )


def poses_aligned(walk_pose: Array, unsh_pose: Array, tol: float | Array = 1e-3) -> Array:
    """Whether two poses (5,) agree within ``tol`` in every component (yaw modulo 2 pi): () bool."""
    d = jnp.abs(walk_pose - unsh_pose)
    yaw = jnp.abs(jnp.mod(d[3] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    return jnp.all(d.at[3].set(yaw) <= tol)


def change_masks(
    walk_depth: Array,
    walk_pose: Array,
    unsh_depth: Array,
    unsh_pose: Array,
    intr: geometry.Intrinsics,
    change_threshold: Array | float,
    floor_margin: float | Array = -jnp.inf,
) -> tuple[Array, Array, Array, Array]:
    """Per-pixel change classification of one frame pair (alignment is the caller's business).

    Args:
      walk_depth: (H, W) walkthrough ray depth.
      walk_pose: (5,) walkthrough pose.
      unsh_depth: (H, W) unshuffle ray depth.
      unsh_pose: (5,) unshuffle pose.
      intr: static intrinsics.
      change_threshold: scalar (traced), metres of depth change along the ray.
      floor_margin: points with z below it are ignored.

    Returns:
      moved (H, W) bool, protruding (H, W) bool, walk_xyz (H, W, 3), unsh_xyz (H, W, 3).
    """
    thr = jnp.asarray(change_threshold, jnp.float32)
    walk_xyz = geometry.depth_to_world(walk_depth, walk_pose, intr)
    unsh_xyz = geometry.depth_to_world(unsh_depth, unsh_pose, intr)
    both = geometry.valid_depth(walk_depth, intr.max_range) & geometry.valid_depth(
        unsh_depth, intr.max_range
    )
    diff = unsh_depth.astype(jnp.float32) - walk_depth.astype(jnp.float32)
    moved = both & (diff > thr) & (walk_xyz[..., 2] >= floor_margin)
    protruding = both & (-diff > thr) & (unsh_xyz[..., 2] >= floor_margin)
    return moved, protruding, walk_xyz, unsh_xyz


def update_diff_cloud(
    cloud: DiffCloud,
    walk_depth: Array,
    walk_rgb_feat: Array,
    walk_pose: Array,
    unsh_depth: Array,
    unsh_feat: Array,
    unsh_pose: Array,
    aligned: Array | bool,
    intr: geometry.Intrinsics,
    change_threshold: Array | float,
    cfg: DiffCloudConfig,
) -> DiffCloud:
    """Adds one aligned frame pair's changes to the diff-cloud (a no-op when not aligned).

    Args:
      cloud: the room's diff-cloud.
      walk_depth: (H, W) float32 walkthrough depth.
      walk_rgb_feat: (H, W, F) walkthrough pixel features.
      walk_pose: (5,) walkthrough pose.
      unsh_depth: (H, W) float32 unshuffle depth.
      unsh_feat: (H, W, F) unshuffle pixel features.
      unsh_pose: (5,) unshuffle pose.
      aligned: () bool (traced): the two frames come from the same pose; False masks out all.
      intr: static intrinsics.
      change_threshold: scalar (traced) depth change, metres.
      cfg: static capacities.

    Returns:
      The updated diff-cloud.
    """
    moved, protr, walk_xyz, unsh_xyz = change_masks(
        walk_depth, walk_pose, unsh_depth, unsh_pose, intr, change_threshold, cfg.floor_margin
    )
    ok = jnp.asarray(aligned, bool)
    f = walk_rgb_feat.shape[-1]
    return DiffCloud(
        moved=insert_points(
            cloud.moved,
            walk_xyz.reshape(-1, 3),
            walk_rgb_feat.reshape(-1, f),
            (moved & ok).reshape(-1),
            cfg.voxel_size,
            cfg.probes,
            cfg.insert_chunk,
        ),
        protruding=insert_points(
            cloud.protruding,
            unsh_xyz.reshape(-1, 3),
            unsh_feat.reshape(-1, f),
            (protr & ok).reshape(-1),
            cfg.voxel_size,
            cfg.probes,
            cfg.insert_chunk,
        ),
    )


def scan_diff_cloud(
    cloud: DiffCloud,
    walk_depth: Array,
    walk_rgb: Array,
    walk_pose: Array,
    unsh_depth: Array,
    unsh_rgb: Array,
    unsh_pose: Array,
    aligned: Array,
    intr: geometry.Intrinsics,
    change_threshold: Array | float,
    cfg: DiffCloudConfig,
    feat_cfg: features_lib.FeatureConfig = features_lib.DEFAULT_FEATURES,
    feat_params=None,
) -> DiffCloud:
    """Folds T frame pairs into the diff-cloud with ``lax.scan``, features computed per step.

    Only RGB is stacked; each step computes its two frames' features (no (T, H, W, F) array).

    Args:
      cloud: the room's diff-cloud.
      walk_depth: (T, H, W) walkthrough depths.
      walk_rgb: (T, H, W, 3) uint8 walkthrough images.
      walk_pose: (T, 5) walkthrough poses.
      unsh_depth: (T, H, W) unshuffle depths.
      unsh_rgb: (T, H, W, 3) uint8 unshuffle images.
      unsh_pose: (T, 5) unshuffle poses.
      aligned: (T,) bool.
      intr: static intrinsics.
      change_threshold: scalar (traced).
      cfg: static capacities (``cfg.feat_dim`` must equal ``feat_cfg.dim``).
      feat_cfg: static feature extractor configuration.
      feat_params: parameters of a learned extractor.

    Returns:
      The diff-cloud after all T pairs.
    """
    if feat_cfg.dim != cfg.feat_dim:
        raise ValueError(f"feat_dim {cfg.feat_dim} != feature extractor dim {feat_cfg.dim}.")

    def step(carry, frame):
        wd, wrgb, wp, ud, urgb, up, ok = frame
        wf = features_lib.pixel_features(wrgb, feat_cfg, feat_params)
        uf = features_lib.pixel_features(urgb, feat_cfg, feat_params)
        carry = update_diff_cloud(carry, wd, wf, wp, ud, uf, up, ok, intr, change_threshold, cfg)
        return carry, None

    frames = (walk_depth, walk_rgb, walk_pose, unsh_depth, unsh_rgb, unsh_pose, aligned)
    cloud, _ = jax.lax.scan(step, cloud, frames)
    return cloud
