"""Contrastive pair data for the geometric encoder: partial views of library objects.

A *view* is what a depth camera sees of one object instance: the instance's parts (box, box,
sphere, capsule slots, ``envs.objects``) form a 4-geom ``GeomTable`` placed at the origin
under a random rotation about +z (objects in the rooms stand upright on surfaces, so yaw is
the rotation the diff-cloud meets; nothing supports the object, so its bottom can be seen
from below). A pinhole grid of ``grid x grid`` rays from a camera 0.6-2.5 m away (azimuth
uniform, elevation -15..75 deg, looking at the object's centre, field of view fitted to the
object's bounding sphere) is cast with ``envs.render.raycast``; the hits are brought to
``num_points`` by farthest point sampling from a random start (``resample_points``, as the
agent resamples entities) over up to ``fps_candidates`` randomly chosen hits; then Gaussian
noise (sigma 5 mm per coordinate) is added and 20% of the valid points are deleted (marked
invalid). Points are in world coordinates (metres).

The hard level's views (``VIEW_LEVELS["hard"]``) are the rooms of ``cavr generate --level
hard``: objects on shelves, inside cupboards and among clutter are seen in part, so with
probability ``occlusion_p`` a view loses a band of its image to an occluder (the hits beyond
a random line across the image, a uniform share up to ``occlusion_max`` of them, are dropped
before sampling: a shelf edge, a door or a book in front).

A *pair* is two views with independent cameras, rotations, noise and deletions: of the same
instance (label 1) or of two different instances (label 0), half of the negatives being
instances of the same family that differ only in their size/shape parameters. Pair ``k``
is positive when ``k % 2 == 0``, a same-family negative when ``k % 4 == 1`` and a
different-family negative when ``k % 4 == 3``. The share of same-family negatives is
``lookalike_share`` (0.5; the hard level's 0.75 makes three negatives in four look-alikes, the
hard rooms' instances of one family in one material: negative ``j = k // 2`` is same-family
when ``ceil((j + 1) s) > ceil(j s)``, which is the ``k % 4`` pattern at ``s = 0.5``).

Each split draws its own instance pool (family ``i % NUM_FAMILIES`` for pool index ``i``)
from its own seed, so train and test instances are disjoint. Everything is seeded: a view's
PRNG key is ``fold_in(fold_in(PRNGKey(seed), split), view)`` and views are rendered in
chunks of a fixed size (``ViewConfig.chunk``), so the same arguments give the same arrays
on the same device (another chunk size draws the same random numbers but may round
differently).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cavr_jax.atomic import write_atomic
from cavr_jax.pointnet2 import resample_points
from envs.objects import NUM_FAMILIES, quat_to_mat, sample_instance
from envs.render import BOX, CAPSULE, SPHERE, GeomTable, raycast

SPLITS = ("train", "test")
GEOM_TYPES = (BOX, BOX, SPHERE, CAPSULE)  # the part slots of envs.objects, in order
FORMAT_VERSION = 2
TEST_FRACTION = 1.0 / 11.0  # 77,000 pairs -> 70,000 train + 7,000 test


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """How a view is rendered and augmented (hashable: a jit static argument).

    Attributes:
      num_points: points per view (the encoder's ``num_points``).
      grid: rays per image side.
      dist_range: camera distance from the object centre, metres.
      elev_range_deg: camera elevation above the object centre, degrees.
      fov_margin: half field of view covers this many bounding-sphere radii.
      fps_candidates: FPS runs over this many randomly chosen hits (all when fewer).
      noise_sigma: Gaussian noise per coordinate, metres.
      delete_fraction: share of the valid points marked invalid.
      chunk: views per compiled batch (the last one is padded); one compilation per config.
      lookalike_share: share of the negatives that are same-family (look-alike) pairs.
      occlusion_p: chance that a view is cut by an occluder.
      occlusion_max: the largest share of a cut view's hits the occluder hides.
    """

    num_points: int = 256
    grid: int = 48
    dist_range: tuple[float, float] = (0.6, 2.5)
    elev_range_deg: tuple[float, float] = (-15.0, 75.0)
    fov_margin: float = 1.15
    fps_candidates: int = 640
    noise_sigma: float = 0.005
    delete_fraction: float = 0.2
    chunk: int = 512
    lookalike_share: float = 0.5
    occlusion_p: float = 0.0
    occlusion_max: float = 0.4


VIEW_LEVELS = {"standard": ViewConfig(),
               "hard": ViewConfig(lookalike_share=0.75, occlusion_p=0.5)}


def level_views(level: str, num_points: int) -> ViewConfig:
    """The views of a generator level (``VIEW_LEVELS``) with ``num_points`` points."""
    if level not in VIEW_LEVELS:
        raise ValueError(f"level '{level}' is not one of {', '.join(VIEW_LEVELS)}")
    return dataclasses.replace(VIEW_LEVELS[level], num_points=num_points)


@dataclasses.dataclass
class InstancePool:
    """Geometry of a split's instances (numpy; index i has family ``i % NUM_FAMILIES``).

    Attributes:
      family: (I,) int32.
      size: (I, 4, 3) float32 part sizes.
      pos: (I, 4, 3) float32 part positions in the object frame.
      rot: (I, 4, 3, 3) float32 part rotations in the object frame.
      active: (I, 4) bool.
      radius: (I,) float32 bounding-sphere radius (norm of the box half-extents).
    """

    family: np.ndarray
    size: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    active: np.ndarray
    radius: np.ndarray


@dataclasses.dataclass
class PairSplit:
    """The pairs of one split and the pool their instances come from.

    Attributes:
      points_a, points_b: (P, N, 3) float32 world points of the two views.
      valid_a, valid_b: (P, N) bool.
      label: (P,) int32, 1 for same instance.
      inst_a, inst_b: (P,) int32 indices into ``pool``.
      pool: InstancePool.
    """

    points_a: np.ndarray
    valid_a: np.ndarray
    points_b: np.ndarray
    valid_b: np.ndarray
    label: np.ndarray
    inst_a: np.ndarray
    inst_b: np.ndarray
    pool: InstancePool

    def __len__(self) -> int:
        return int(self.label.shape[0])


def split_sizes(pairs: int, test_fraction: float = TEST_FRACTION) -> tuple[int, int]:
    """(train, test) pair counts for ``pairs`` in all: 77,000 -> (70,000, 7,000)."""
    n_test = max(2, round(pairs * test_fraction))
    return pairs - n_test, n_test


def make_pool(n_instances: int, seed: int, split: int) -> InstancePool:
    """Draws ``n_instances`` instances, families cycling, from ``default_rng([seed, split])``."""
    rng = np.random.default_rng([seed, split])
    inst = [sample_instance(rng, i % NUM_FAMILIES) for i in range(n_instances)]
    rot = np.array([[quat_to_mat(q) for q in o.quat] for o in inst], np.float32)
    return InstancePool(
        family=np.array([o.family for o in inst], np.int32),
        size=np.array([o.size for o in inst], np.float32),
        pos=np.array([o.pos for o in inst], np.float32),
        rot=rot,
        active=np.array([o.active for o in inst], bool),
        radius=np.array([np.linalg.norm(o.half_extents) for o in inst], np.float32),
    )


def same_family_negative(n_pairs: int, share: float) -> np.ndarray:
    """(P,) bool: pair k is a same-family negative (the pattern of the module doc)."""
    k = np.arange(n_pairs)
    j = k // 2
    return (k % 2 == 1) & (np.ceil((j + 1) * share) > np.ceil(j * share))


def _partners(rng: np.random.Generator, n_pairs: int, n_pool: int,
              share: float = 0.5) -> tuple[np.ndarray, ...]:
    """Pair labels and instance indices following the pattern of the module doc."""
    k = np.arange(n_pairs)
    label = (k % 2 == 0).astype(np.int32)
    a = rng.integers(0, n_pool, n_pairs)
    per_family = n_pool // NUM_FAMILIES
    same = (a + NUM_FAMILIES * rng.integers(1, per_family, n_pairs)) % n_pool
    other = a + rng.integers(1, NUM_FAMILIES, n_pairs) + NUM_FAMILIES * rng.integers(
        0, per_family, n_pairs
    )
    b = np.where(label == 1, a, np.where(same_family_negative(n_pairs, share), same,
                                         other % n_pool))
    return label, a.astype(np.int32), b.astype(np.int32)


def _rot_z(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                      jnp.stack([zero, zero, one])])


def render_view(key, size, pos, rot, active, radius, cfg: ViewConfig):
    """One augmented partial view of one instance.

    Args:
      key: PRNG key.
      size: (4, 3) part sizes; pos: (4, 3) and rot: (4, 3, 3) parts in the object frame.
      active: (4,) bool parts used; radius: () bounding-sphere radius, metres.
      cfg: static ViewConfig.

    Returns:
      points (num_points, 3) float32 world coordinates and valid (num_points,) bool.
    """
    k_yaw, k_dist, k_az, k_el, k_fps, k_noise, k_del = jax.random.split(key, 7)
    r_obj = _rot_z(jax.random.uniform(k_yaw, (), maxval=2 * jnp.pi))
    xpos = pos @ r_obj.T
    xmat = jnp.einsum("ij,gjk->gik", r_obj, rot)
    dist = jax.random.uniform(k_dist, (), minval=cfg.dist_range[0], maxval=cfg.dist_range[1])
    az = jax.random.uniform(k_az, (), maxval=2 * jnp.pi)
    el = jnp.deg2rad(jax.random.uniform(
        k_el, (), minval=cfg.elev_range_deg[0], maxval=cfg.elev_range_deg[1]))
    origin = dist * jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
    fwd = -origin / dist
    right = jnp.stack([-jnp.sin(az), jnp.cos(az), 0.0])  # horizontal, perpendicular to fwd
    up = jnp.cross(right, fwd)
    half = jnp.arcsin(jnp.minimum(cfg.fov_margin * radius / dist, 0.95))
    u = (jnp.arange(cfg.grid, dtype=jnp.float32) + 0.5) / cfg.grid * 2.0 - 1.0
    uu, vv = jnp.meshgrid(u, -u)
    dirs = (fwd + jnp.tan(half) * (uu.reshape(-1, 1) * right + vv.reshape(-1, 1) * up))
    dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    table = GeomTable(GEOM_TYPES, size, jnp.ones((4, 4), jnp.float32),
                      jnp.zeros((4, 4), jnp.float32), active)
    t, _ = raycast(xpos, xmat, table, origin, dirs)
    hit = jnp.isfinite(t)
    if cfg.occlusion_p > 0.0:
        hit = hit & ~occluder_mask(jax.random.fold_in(key, 1), hit, uu.reshape(-1),
                                   vv.reshape(-1), cfg)
    cloud = origin + jnp.where(hit, t, 0.0)[:, None] * dirs
    # Farthest point sampling over a random subset of the hits (FPS over every ray costs
    # about 3x more and gives nearly the same spread).
    k_sub, k_fps = jax.random.split(k_fps)
    n_cand = max(cfg.num_points, min(cfg.fps_candidates, cfg.grid * cfg.grid))
    score, cand = jax.lax.top_k(jnp.where(hit, jax.random.uniform(k_sub, hit.shape), -1.0),
                                n_cand)
    points, valid = resample_points(cloud[cand], score >= 0, cfg.num_points, k_fps)
    points = points + cfg.noise_sigma * jax.random.normal(k_noise, points.shape)
    score = jnp.where(valid, jax.random.uniform(k_del, valid.shape), 2.0)
    rank = jnp.argsort(jnp.argsort(score))
    n_delete = jnp.floor(cfg.delete_fraction * jnp.sum(valid)).astype(jnp.int32)
    return points.astype(jnp.float32), valid & (rank >= n_delete)


def occluder_mask(key, hit, uu, vv, cfg: ViewConfig):
    """(R,) bool: the rays an occluder hides, with probability ``cfg.occlusion_p``: the hits
    beyond a random line across the image, a uniform share up to ``cfg.occlusion_max`` of
    the view's hits."""
    k_on, k_dir, k_share = jax.random.split(key, 3)
    angle = jax.random.uniform(k_dir, (), maxval=2 * jnp.pi)
    proj = jnp.where(hit, uu * jnp.cos(angle) + vv * jnp.sin(angle), -jnp.inf)
    rank = jnp.argsort(jnp.argsort(proj))  # the misses rank lowest
    n_cut = jnp.floor(jax.random.uniform(k_share, (), maxval=cfg.occlusion_max)
                      * jnp.sum(hit)).astype(jnp.int32)
    on = jax.random.uniform(k_on, ()) < cfg.occlusion_p
    return on & hit & (rank >= hit.shape[0] - n_cut)


@functools.partial(jax.jit, static_argnums=(2,))
def _render_chunk(base_key, view_index, cfg: ViewConfig, size, pos, rot, active, radius):
    keys = jax.vmap(lambda i: jax.random.fold_in(base_key, i))(view_index)
    fn = lambda k, s, p, r, a, rad: render_view(k, s, p, r, a, rad, cfg)
    return jax.vmap(fn)(keys, size, pos, rot, active, radius)


def render_views(pool: InstancePool, instance: np.ndarray, seed: int, split: int,
                 cfg: ViewConfig, progress=None) -> tuple[np.ndarray, ...]:
    """Renders view ``v`` of instance ``instance[v]`` for all v, in chunks of ``cfg.chunk``.

    Returns:
      points (V, N, 3) float32 and valid (V, N) bool.
    """
    n = len(instance)
    base = jax.random.fold_in(jax.random.PRNGKey(seed), split)
    points = np.zeros((n, cfg.num_points, 3), np.float32)
    valid = np.zeros((n, cfg.num_points), bool)
    chunk = cfg.chunk
    for start in range(0, n, chunk):
        idx = np.arange(start, start + chunk)
        inst = instance[np.minimum(idx, n - 1)]  # the last chunk is padded to a fixed shape
        p, v = _render_chunk(base, jnp.asarray(idx, jnp.int32), cfg, pool.size[inst],
                             pool.pos[inst], pool.rot[inst], pool.active[inst], pool.radius[inst])
        stop = min(start + chunk, n)
        points[start:stop] = np.asarray(p)[: stop - start]
        valid[start:stop] = np.asarray(v)[: stop - start]
        if progress is not None:
            progress(stop - start)
    return points, valid


def make_split(split: str, n_pairs: int, seed: int, cfg: ViewConfig = ViewConfig(),
               progress=None) -> PairSplit:
    """Generates the pairs of ``split`` ("train" or "test"); the pool holds ~1 instance a pair.

    The test split depends only on ``(n_pairs, seed, cfg)``, not on the train split's size.
    """
    sid = SPLITS.index(split)
    n_pool = NUM_FAMILIES * max(2, math.ceil(n_pairs / NUM_FAMILIES))
    pool = make_pool(n_pool, seed, sid)
    label, a, b = _partners(np.random.default_rng([seed, sid, 7]), n_pairs, n_pool,
                            cfg.lookalike_share)
    inst = np.stack([a, b], axis=1).reshape(-1)  # view 2k is side a of pair k, 2k+1 side b
    points, valid = render_views(pool, inst, seed, sid, cfg, progress=progress)
    points, valid = points.reshape(n_pairs, 2, -1, 3), valid.reshape(n_pairs, 2, -1)
    return PairSplit(points[:, 0], valid[:, 0], points[:, 1], valid[:, 1], label, a, b, pool)


def _meta(pairs: int, seed: int, cfg: ViewConfig) -> np.ndarray:
    row = [FORMAT_VERSION, pairs, seed, cfg.num_points, cfg.grid, *cfg.dist_range,
           *cfg.elev_range_deg, cfg.fov_margin, cfg.fps_candidates, cfg.noise_sigma,
           cfg.delete_fraction, cfg.chunk, cfg.lookalike_share, cfg.occlusion_p,
           cfg.occlusion_max]
    return np.array(row, np.float64)


def save_pairs(path: str | os.PathLike, splits: dict, meta: np.ndarray) -> None:
    """Writes the splits (dataclasses whose fields are arrays and a ``pool`` dataclass of
    arrays: ``PairSplit``, ``train.visual_pairs.VisualPairSplit``) to one npz under
    ``meta`` (temporary name, then rename; no pickled objects)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"meta": meta}
    for name, s in splits.items():
        for f in dataclasses.fields(s):
            if f.name != "pool":
                arrays[f"{name}/{f.name}"] = getattr(s, f.name)
        arrays.update({f"{name}/pool_{f.name}": getattr(s.pool, f.name)
                       for f in dataclasses.fields(s.pool)})
    write_atomic(path, lambda f: np.savez(f, **arrays))


def load_pairs(path: Path, meta: np.ndarray, split_type=PairSplit, pool_type=InstancePool
               ) -> dict | None:
    """The cached splits of ``split_type`` if ``path`` holds them for exactly ``meta``, else
    None (a missing, damaged or differently configured file)."""
    fields = [f.name for f in dataclasses.fields(split_type) if f.name != "pool"]
    pool_fields = [f.name for f in dataclasses.fields(pool_type)]
    try:
        with np.load(path, allow_pickle=False) as z:
            if "meta" not in z or not np.array_equal(z["meta"], meta):
                return None
            return {
                name: split_type(
                    **{f: z[f"{name}/{f}"] for f in fields},
                    pool=pool_type(**{f: z[f"{name}/pool_{f}"] for f in pool_fields}),
                )
                for name in SPLITS
            }
    except (OSError, ValueError, KeyError, EOFError):
        return None


def load_or_make_pairs(path: str | os.PathLike | None, pairs: int, seed: int,
                       cfg: ViewConfig = ViewConfig(), progress: bool = False
                       ) -> dict[str, PairSplit]:
    """Both splits of ``pairs`` pairs, read from the npz cache at ``path`` when it matches.

    A missing, damaged or differently configured cache is (re)generated and written.
    """
    return cached_splits(path, pairs, _meta(pairs, seed, cfg),
                         lambda name, n, progress: make_split(name, n, seed, cfg, progress),
                         progress)


def cached_splits(path, pairs: int, meta: np.ndarray, make, progress: bool = False,
                  split_type=PairSplit, pool_type=InstancePool) -> dict:
    """Both splits of ``pairs`` pairs (10:1, ``split_sizes``) from the npz at ``path`` when it
    holds them for ``meta``, else made by ``make(split_name, n_pairs, progress_callback)``
    (two views a pair, counted on a tqdm bar with ``progress``) and written there."""
    if path is not None and Path(path).is_file():
        cached = load_pairs(Path(path), meta, split_type, pool_type)
        if cached is not None:
            return cached
    sizes = dict(zip(SPLITS, split_sizes(pairs)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=2 * pairs, desc="rendering views", unit="view")
    splits = {name: make(name, n, bar.update if bar else None) for name, n in sizes.items()}
    if bar is not None:
        bar.close()
    if path is not None:
        save_pairs(path, splits, meta)
    return splits
