"""Contrastive pair data for the learned visual extractor: rendered RGB views of library objects.

A *view* is a small RGB frame of one object instance alone at the origin: its parts (box, box,
sphere, capsule slots, ``envs.objects``) with their colours and procedural textures form a
4-geom ``GeomTable`` under a random rotation about +z (objects stand upright in the rooms),
drawn by ``envs.render.render`` (a ``resolution x resolution`` pinhole camera of ``fovy_deg``;
camera azimuth uniform, elevation ``elev_range_deg`` above the object's centre, looking at it,
at the distance where the object's bounding sphere fills a share ``fill_range`` of the half
field of view). Pixels that miss the object show a flat background of a random household
colour (``envs.levels.PALETTE``, dimmed by up to ``background_dim``). Then the view's lighting
changes: the whole frame is multiplied by a brightness gain (uniform in ``gain_range``) and a
colour cast (each channel times ``1 + u``, ``u`` uniform in ``[-cast, cast]``), Gaussian
pixel noise (``noise_sigma``) is added, and the frame is rounded to uint8. Each view keeps
the object's pixel mask (``geom_id >= 0``): an object-level embedding is the masked mean of
per-pixel features, L2-normalised (``cavr_jax.visual_encoder.embed_masked``).

Instances come in *look sets* of ``set_size``: instances of one family and one look (the
hard level's look-alikes, ``envs.hard.draw_objects``), differing only in size and detail. A
set's look is a household material (``envs.levels.draw_material`` and ``material_look``,
drawn once for the set) with probability ``palette_share``, else a standard-level look (a
random hue with a random plain, checker or stripes texture, also shared by the set). Pool
index ``i`` is member ``i % set_size`` of set ``i // set_size``, and set ``s`` has family
``s % NUM_FAMILIES``.

A *pair* is two views with independent cameras, rotations, backgrounds and lighting: of the
same instance (label 1, pair ``k`` with ``k % 2 == 0``) or of two instances (label 0). A
share ``lookalike_share`` of the negatives are *look-alikes* (another member of the first
instance's look set: same family, same look), chosen by ``train.pairs.same_family_negative``
(0.75: three negatives in four, as the hard level); the other negatives take an instance of
any other set (another family, or the same family in another look).

Each split draws its own pool from its own seed, so train and test instances are disjoint.
Everything is seeded: a view's PRNG key is ``fold_in(fold_in(PRNGKey(seed), split), view)``
(a view with fewer than ``min_pixels`` object pixels is drawn again from ``fold_in(key,
attempt)``, ``render_views``) and views are rendered in chunks of ``chunk``, so the same
arguments give the same arrays on the same device.
"""

from __future__ import annotations

import colorsys
import dataclasses
import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from envs import levels
from envs.camera import CameraConfig
from envs.objects import (
    NUM_FAMILIES,
    TEX_CHECKER,
    TEX_PLAIN,
    TEX_STRIPES,
    quat_to_mat,
    sample_instance,
)
from envs.render import GeomTable, render
from train.pairs import (
    GEOM_TYPES,
    SPLITS,
    cached_splits,
    same_family_negative,
)

FORMAT_VERSION = 1
_PALETTE_RGB = np.array([rgb for _, rgb, *_ in levels.PALETTE], np.float32)


@dataclasses.dataclass(frozen=True)
class VisualViewConfig:
    """How views are rendered and paired (hashable: a jit static argument).

    Attributes:
      resolution: frame side in pixels.
      fovy_deg: the camera's field of view.
      fill_range: share of the half field of view the bounding sphere's radius fills.
      elev_range_deg: camera elevation above the object centre, degrees.
      gain_range: brightness gain of a view's lighting.
      cast: largest relative change of one colour channel (the colour cast).
      noise_sigma: Gaussian pixel noise, in units of full scale.
      background_dim: a background colour is dimmed by a factor uniform in [1 - this, 1].
      set_size: instances per look set (at least 2).
      palette_share: share of the look sets in a household material (the rest standard).
      lookalike_share: share of the negatives that are look-alikes.
      chunk: views per compiled batch (the last one is padded).
      min_pixels: a view with fewer object pixels is drawn again (``render_views``).
      tries: draws of such a view at most.
    """

    resolution: int = 32
    fovy_deg: float = 60.0
    fill_range: tuple[float, float] = (0.6, 0.95)
    elev_range_deg: tuple[float, float] = (-10.0, 70.0)
    gain_range: tuple[float, float] = (0.7, 1.3)
    cast: float = 0.06
    noise_sigma: float = 0.01
    background_dim: float = 0.5
    set_size: int = 3
    palette_share: float = 0.75
    lookalike_share: float = 0.75
    chunk: int = 256
    min_pixels: int = 4
    tries: int = 4

    def __post_init__(self):
        for name in ("resolution", "set_size", "chunk", "min_pixels", "tries"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}.")
        if self.set_size < 2:
            raise ValueError(f"set_size must be at least 2 (look-alikes), got {self.set_size}.")
        for name in ("palette_share", "lookalike_share", "background_dim"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}.")
        lo, hi = self.fill_range
        if not 0.0 < lo <= hi < 1.0:
            raise ValueError(f"fill_range must satisfy 0 < lo <= hi < 1, got {self.fill_range}.")
        object.__setattr__(self, "fill_range", (float(lo), float(hi)))
        object.__setattr__(self, "elev_range_deg", tuple(map(float, self.elev_range_deg)))
        object.__setattr__(self, "gain_range", tuple(map(float, self.gain_range)))

    @property
    def camera(self) -> CameraConfig:
        return CameraConfig(resolution=self.resolution, fovy_deg=self.fovy_deg)


DEFAULT_VIEWS = VisualViewConfig()


@dataclasses.dataclass
class VisualPool:
    """A split's instances (numpy; index i is member ``i % set_size`` of set ``i // set_size``).

    Attributes:
      family: (I,) int32.
      look_set: (I,) int32 the look set; same set = same family and same look.
      material: (I,) int32 palette index of the look, -1 for a standard-level look.
      size: (I, 4, 3) float32 part sizes.
      pos: (I, 4, 3) float32 part positions in the object frame.
      rot: (I, 4, 3, 3) float32 part rotations in the object frame.
      active: (I, 4) bool.
      rgba: (I, 4, 4) float32 part colours.
      texture: (I, 4, 4) float32 part textures ``[kind, cycles per metre, contrast, phase]``.
      radius: (I,) float32 bounding-sphere radius (norm of the box half-extents).
    """

    family: np.ndarray
    look_set: np.ndarray
    material: np.ndarray
    size: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    active: np.ndarray
    rgba: np.ndarray
    texture: np.ndarray
    radius: np.ndarray


@dataclasses.dataclass
class VisualPairSplit:
    """The pairs of one split.

    Attributes:
      rgb_a, rgb_b: (P, H, W, 3) uint8 frames of the two views.
      mask_a, mask_b: (P, H, W) bool object pixels.
      label: (P,) int32, 1 for the same instance.
      inst_a, inst_b: (P,) int32 indices into ``pool``.
      pool: VisualPool.
    """

    rgb_a: np.ndarray
    mask_a: np.ndarray
    rgb_b: np.ndarray
    mask_b: np.ndarray
    label: np.ndarray
    inst_a: np.ndarray
    inst_b: np.ndarray
    pool: VisualPool

    def __len__(self) -> int:
        return int(self.label.shape[0])

    @property
    def lookalike(self) -> np.ndarray:
        """(P,) bool: a negative pair of one look set (same family and look)."""
        same = self.pool.look_set[self.inst_a] == self.pool.look_set[self.inst_b]
        return (self.label == 0) & same


def standard_look(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (3,), texture (4,)) of the standard level: a random hue (the ranges of
    ``envs.objects``) with a random plain, checker or stripes texture."""
    rgb = np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.25, 0.9),
                                       rng.uniform(0.35, 0.95)))
    kind = rng.choice([TEX_PLAIN, TEX_CHECKER, TEX_STRIPES], p=[0.4, 0.3, 0.3])
    return rgb, np.array([kind, rng.uniform(8, 30), rng.uniform(0.15, 0.5), rng.uniform()])


def make_pool(n_sets: int, seed: int, split: int,
              cfg: VisualViewConfig = DEFAULT_VIEWS) -> VisualPool:
    """Draws ``n_sets`` look sets of ``cfg.set_size`` from ``default_rng([seed, split, 11])``."""
    rng = np.random.default_rng([seed, split, 11])
    inst, look_set, material = [], [], []
    for s in range(n_sets):
        family = s % NUM_FAMILIES
        if rng.uniform() < cfg.palette_share:
            mat = levels.draw_material(rng)
            look = levels.material_look(rng, mat)
        else:
            mat, look = -1, standard_look(rng)
        for _ in range(cfg.set_size):
            inst.append(sample_instance(rng, family, look=look))
            look_set.append(s)
            material.append(mat)
    return VisualPool(
        family=np.array([o.family for o in inst], np.int32),
        look_set=np.array(look_set, np.int32),
        material=np.array(material, np.int32),
        size=np.array([o.size for o in inst], np.float32),
        pos=np.array([o.pos for o in inst], np.float32),
        rot=np.array([[quat_to_mat(q) for q in o.quat] for o in inst], np.float32),
        active=np.array([o.active for o in inst], bool),
        rgba=np.array([o.rgba for o in inst], np.float32),
        texture=np.array([o.texture for o in inst], np.float32),
        radius=np.array([np.linalg.norm(o.half_extents) for o in inst], np.float32),
    )


def partners(rng: np.random.Generator, n_pairs: int, n_sets: int, set_size: int,
             share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(label, inst_a, inst_b) of ``n_pairs`` pairs, following the module doc's pattern."""
    k = np.arange(n_pairs)
    label = (k % 2 == 0).astype(np.int32)
    n_pool = n_sets * set_size
    a = rng.integers(0, n_pool, n_pairs)
    s, m = a // set_size, a % set_size
    alike = s * set_size + (m + rng.integers(1, set_size, n_pairs)) % set_size
    other = ((s + rng.integers(1, n_sets, n_pairs)) % n_sets) * set_size + rng.integers(
        0, set_size, n_pairs)
    b = np.where(label == 1, a, np.where(same_family_negative(n_pairs, share), alike, other))
    return label, a.astype(np.int32), b.astype(np.int32)


def _rot_z(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                      jnp.stack([zero, zero, one])])


def render_view(key, size, pos, rot, active, rgba, texture, radius, cfg: VisualViewConfig):
    """One augmented view of one instance.

    Args:
      key: PRNG key.
      size: (4, 3) part sizes; pos (4, 3) and rot (4, 3, 3): parts in the object frame.
      active: (4,) bool; rgba (4, 4), texture (4, 4): the parts' looks.
      radius: () bounding-sphere radius, metres.
      cfg: static VisualViewConfig.

    Returns:
      rgb (R, R, 3) uint8 and mask (R, R) bool (the object's pixels).
    """
    k_yaw, k_fill, k_az, k_el, k_bg, k_dim, k_gain, k_cast, k_noise = jax.random.split(key, 9)
    r_obj = _rot_z(jax.random.uniform(k_yaw, (), maxval=2 * jnp.pi))
    xpos = pos @ r_obj.T
    xmat = jnp.einsum("ij,gjk->gik", r_obj, rot)
    half = math.radians(cfg.fovy_deg) / 2.0
    fill = jax.random.uniform(k_fill, (), minval=cfg.fill_range[0], maxval=cfg.fill_range[1])
    dist = radius / jnp.sin(fill * half)
    az = jax.random.uniform(k_az, (), maxval=2 * jnp.pi)
    el = jnp.deg2rad(jax.random.uniform(k_el, (), minval=cfg.elev_range_deg[0],
                                        maxval=cfg.elev_range_deg[1]))
    eye = dist * jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
    pose = jnp.concatenate([eye, jnp.stack([az + jnp.pi, -el])])
    table = GeomTable(GEOM_TYPES, size, rgba, texture, active)
    frame = render(xpos, xmat, table, pose, cfg.camera)
    mask = frame["geom_id"] >= 0
    bg = jnp.asarray(_PALETTE_RGB)[jax.random.randint(k_bg, (), 0, len(_PALETTE_RGB))]
    bg = bg * jax.random.uniform(k_dim, (), minval=1.0 - cfg.background_dim, maxval=1.0)
    colour = jnp.where(mask[..., None], frame["rgb"].astype(jnp.float32) / 255.0, bg)
    gain = jax.random.uniform(k_gain, (), minval=cfg.gain_range[0], maxval=cfg.gain_range[1])
    tint = 1.0 + jax.random.uniform(k_cast, (3,), minval=-cfg.cast, maxval=cfg.cast)
    colour = colour * gain * tint + cfg.noise_sigma * jax.random.normal(k_noise, colour.shape)
    rgb = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    return rgb, mask


@functools.partial(jax.jit, static_argnums=(3,))
def _render_chunk(base_key, view_index, attempt, cfg: VisualViewConfig, *parts):
    def key(i):
        k = jax.random.fold_in(base_key, i)
        return jnp.where(attempt > 0, jax.random.fold_in(k, attempt), k)

    fn = lambda k, *p: render_view(k, *p, cfg)
    return jax.vmap(fn)(jax.vmap(key)(view_index), *parts)


_VIEW_PARTS = ("size", "pos", "rot", "active", "rgba", "texture", "radius")


def render_views(pool: VisualPool, instance: np.ndarray, seed: int, split: int,
                 cfg: VisualViewConfig = DEFAULT_VIEWS, progress=None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Renders view ``v`` of instance ``instance[v]`` for all v, in chunks of ``cfg.chunk``.

    A view showing fewer than ``cfg.min_pixels`` object pixels (a thin object seen edge-on
    between the pixel rays) is drawn again with the key ``fold_in(key, attempt)``, up to
    ``cfg.tries`` draws in all; the draw with the most object pixels is kept.

    Returns:
      rgb (V, R, R, 3) uint8 and mask (V, R, R) bool.
    """
    n, r = len(instance), cfg.resolution
    base = jax.random.fold_in(jax.random.PRNGKey(seed), split)
    rgb = np.zeros((n, r, r, 3), np.uint8)
    mask = np.zeros((n, r, r), bool)
    todo = np.arange(n)
    for attempt in range(cfg.tries):
        for start in range(0, len(todo), cfg.chunk):
            views = todo[start:start + cfg.chunk]
            idx = views[np.minimum(np.arange(cfg.chunk), len(views) - 1)]  # padded chunk
            parts = [getattr(pool, name)[instance[idx]] for name in _VIEW_PARTS]
            c, m = _render_chunk(base, jnp.asarray(idx, jnp.int32), jnp.int32(attempt), cfg,
                                 *parts)
            c, m = np.asarray(c)[: len(views)], np.asarray(m)[: len(views)]
            better = (m.sum((1, 2)) > mask[views].sum((1, 2))) | (attempt == 0)
            rgb[views[better]], mask[views[better]] = c[better], m[better]
            if progress is not None and attempt == 0:
                progress(len(views))
        todo = np.flatnonzero(mask.sum((1, 2)) < cfg.min_pixels)
        if not len(todo):
            break
    return rgb, mask


def make_split(split: str, n_pairs: int, seed: int, cfg: VisualViewConfig = DEFAULT_VIEWS,
               progress=None) -> VisualPairSplit:
    """The pairs of ``split`` ("train" or "test"); the pool holds about one instance a pair.

    The test split depends only on ``(n_pairs, seed, cfg)``.
    """
    sid = SPLITS.index(split)
    n_sets = max(2, math.ceil(n_pairs / cfg.set_size))
    pool = make_pool(n_sets, seed, sid, cfg)
    label, a, b = partners(np.random.default_rng([seed, sid, 7]), n_pairs, n_sets,
                           cfg.set_size, cfg.lookalike_share)
    inst = np.stack([a, b], axis=1).reshape(-1)  # view 2k is side a of pair k, 2k+1 side b
    rgb, mask = render_views(pool, inst, seed, sid, cfg, progress=progress)
    r = cfg.resolution
    rgb, mask = rgb.reshape(n_pairs, 2, r, r, 3), mask.reshape(n_pairs, 2, r, r)
    return VisualPairSplit(rgb[:, 0], mask[:, 0], rgb[:, 1], mask[:, 1], label, a, b, pool)


def pairs_meta(pairs: int, seed: int, cfg: VisualViewConfig) -> np.ndarray:
    """The numbers a cache must match: format, pairs, seed and every view setting."""
    row = [FORMAT_VERSION, pairs, seed, cfg.resolution, cfg.fovy_deg, *cfg.fill_range,
           *cfg.elev_range_deg, *cfg.gain_range, cfg.cast, cfg.noise_sigma, cfg.background_dim,
           cfg.set_size, cfg.palette_share, cfg.lookalike_share, cfg.chunk, cfg.min_pixels,
           cfg.tries]
    return np.array(row, np.float64)


def load_or_make_pairs(path: str | os.PathLike | None, pairs: int, seed: int,
                       cfg: VisualViewConfig = DEFAULT_VIEWS, progress: bool = False
                       ) -> dict[str, VisualPairSplit]:
    """Both splits of ``pairs`` pairs (10:1, ``train.pairs.split_sizes``), read from the npz
    cache at ``path`` when it matches; a missing, damaged or other cache is (re)made."""
    return cached_splits(path, pairs, pairs_meta(pairs, seed, cfg),
                         lambda name, n, progress: make_split(name, n, seed, cfg, progress),
                         progress, VisualPairSplit, VisualPool)
