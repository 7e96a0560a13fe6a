"""PointNet++ geometric encoder for entity point clouds (Flax linen).

An entity (a cluster of the diff-cloud) is a fixed-size cloud ``points (N, 3)`` with a
``valid (N,)`` mask. The encoder maps it to an L2-normalised embedding ``geo`` used in the
matching weight ``cos(geo_m, geo_p) + cos(vis_m, vis_p)``.

Input normalisation happens inside the encoder: the valid points are centred on their
centroid and divided by ``scale``, the largest distance of a valid point from the
centroid. The normalised cloud therefore lies in the unit ball (the set-abstraction radii
are in these units) and absolute position does not matter. Size is kept as one extra
global feature, ``log(scale)`` (``scale`` in input units, metres), concatenated to the
global feature before the embedding head.

Network: two set-abstraction levels (centres by farthest point sampling, neighbours by
ball query, relative coordinates divided by the radius, shared MLP, masked max-pool), a
global set-abstraction level over the remaining centres, then an MLP head.

Everything works on one cloud; batch with ``jax.vmap`` or use ``encode_batch``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import Array, lax

Params = Any  # a Flax parameter tree: the "params" collection of the encoder

_MIN_SCALE = 1e-6


def _check_widths(name: str, widths: Any) -> tuple[int, ...]:
    """Returns ``widths`` as a tuple of positive ints or raises one clear ValueError."""
    if isinstance(widths, (str, bytes)) or not hasattr(widths, "__iter__"):
        raise ValueError(f"{name} must be a sequence of positive ints, got {widths!r}.")
    widths = tuple(widths)
    if not widths or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in widths):
        raise ValueError(f"{name} must be a non-empty sequence of positive ints, got {widths!r}.")
    return widths


def _check_positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}.")


@dataclasses.dataclass(frozen=True)
class SetAbstractionConfig:
    """One set-abstraction level.

    Attributes:
      num_centres: centres sampled by FPS.
      radius: ball-query radius, in normalised units (the cloud fits the unit ball).
      k: neighbours per centre.
      widths: shared-MLP layer widths.
    """

    num_centres: int
    radius: float
    k: int
    widths: tuple[int, ...]

    def __post_init__(self):
        _check_positive_int("num_centres", self.num_centres)
        _check_positive_int("k", self.k)
        number = isinstance(self.radius, (int, float)) and not isinstance(self.radius, bool)
        if not (number and self.radius > 0):
            raise ValueError(f"radius must be a positive number, got {self.radius!r}.")
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "widths", _check_widths("widths", self.widths))


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """The encoder network; hashable (a jit static argument) and JSON-serialisable.

    Attributes:
      num_points: points per entity cloud the encoder takes (see ``resample_points``).
      sa1: first set-abstraction level.
      sa2: second set-abstraction level.
      global_widths: shared-MLP widths of the global level.
      head_widths: hidden widths of the embedding head.
      embed_dim: embedding size.
    """

    num_points: int = 256
    sa1: SetAbstractionConfig = SetAbstractionConfig(64, 0.2, 16, (32, 32, 64))
    sa2: SetAbstractionConfig = SetAbstractionConfig(16, 0.4, 16, (64, 64, 128))
    global_widths: tuple[int, ...] = (128, 256)
    head_widths: tuple[int, ...] = (128,)
    embed_dim: int = 64

    def __post_init__(self):
        _check_positive_int("num_points", self.num_points)
        _check_positive_int("embed_dim", self.embed_dim)
        for name in ("sa1", "sa2"):
            if not isinstance(getattr(self, name), SetAbstractionConfig):
                raise TypeError(f"{name} must be a SetAbstractionConfig.")
        object.__setattr__(
            self, "global_widths", _check_widths("global_widths", self.global_widths)
        )
        head = tuple(self.head_widths)  # may be empty: a single Dense head
        object.__setattr__(self, "head_widths", head and _check_widths("head_widths", head))
        for name, level, available in (
            ("sa1", self.sa1, self.num_points),
            ("sa2", self.sa2, self.sa1.num_centres),
        ):
            if level.num_centres > available or level.k > available:
                raise ValueError(
                    f"{name}.num_centres and {name}.k must be at most {available}, the points "
                    f"its input has, got {level.num_centres} and {level.k}."
                )

    def to_dict(self) -> dict:
        """Returns a JSON-serialisable dict (tuples become lists)."""
        return json_ready(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: Any) -> EncoderConfig:
        """Builds a config from ``to_dict`` output.

        Raises:
          ValueError or TypeError: unknown or missing keys, or a bad value.
        """
        _check_keys("encoder config", data, cls)
        kwargs = dict(data)
        for name in ("sa1", "sa2"):
            _check_keys(name, kwargs[name], SetAbstractionConfig)
            kwargs[name] = SetAbstractionConfig(**kwargs[name])
        return cls(**kwargs)


def json_ready(value: Any) -> Any:
    """Turns tuples into lists, recursively, so ``value`` round-trips through JSON."""
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    return [json_ready(v) for v in value] if isinstance(value, (list, tuple)) else value


def _check_keys(name: str, data: Any, cls: type) -> None:
    if not isinstance(data, dict):
        raise TypeError(f"{name} must be a JSON object, got {type(data).__name__}.")
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(fields))
    missing = [f for f in fields if f not in data]
    if unknown or missing:
        raise ValueError(
            f"{name} has unknown keys {unknown} and missing keys {missing}; "
            f"expected exactly {fields}."
        )


def farthest_point_sampling(
    points: Array, valid: Array, num_samples: int, start_index: int | Array = 0
) -> Array:
    """Classic farthest point sampling over the valid points.

    The first pick is ``start_index`` if that point is valid, else the first valid point.
    Each next pick is the valid point farthest (squared Euclidean) from all picks so far,
    ties going to the lowest index (``argmax``). When only ``n_valid < num_samples`` points
    are valid, slot ``i >= n_valid`` repeats slot ``i % n_valid`` (the picks cycle in
    order). With no valid point at all every slot holds 0.

    Args:
      points: (N, 3) coordinates (extra columns are ignored).
      valid: (N,) bool mask.
      num_samples: number of picks M (static).
      start_index: scalar int in [0, N), may be traced.

    Returns:
      (M,) int32 indices into ``points``.
    """
    xyz = points[:, :3]
    valid = valid.astype(bool)
    start_index = jnp.asarray(start_index, jnp.int32)
    start = jnp.where(valid[start_index], start_index, jnp.argmax(valid).astype(jnp.int32))

    def pick(i, carry):
        indices, min_dist, last = carry
        dist = jnp.sum((xyz - xyz[last]) ** 2, axis=-1)
        min_dist = jnp.where(valid, jnp.minimum(min_dist, dist), -1.0)
        nxt = jnp.argmax(min_dist).astype(jnp.int32)
        return indices.at[i].set(nxt), min_dist, nxt

    min_dist = jnp.where(valid, jnp.inf, -1.0).astype(xyz.dtype)
    indices = jnp.zeros((num_samples,), jnp.int32).at[0].set(start)
    indices, _, _ = lax.fori_loop(1, num_samples, pick, (indices, min_dist, start))
    n_valid = jnp.sum(valid)
    slot = jnp.arange(num_samples)
    return jnp.where(slot < n_valid, indices, indices[slot % jnp.maximum(n_valid, 1)])


def ball_query(
    points: Array, valid: Array, centres: Array, radius: float, k: int
) -> tuple[Array, Array]:
    """The k nearest valid points within ``radius`` of each centre (``lax.top_k``).

    Found neighbours come nearest first (ties: lowest index). Slots beyond the found ones
    repeat the first found index with mask False; a centre with no neighbour gets mask all
    False (and in-range indices). A centre that is a valid point always finds itself.

    Args:
      points: (N, 3) coordinates.
      valid: (N,) bool mask.
      centres: (M, 3) query centres.
      radius: ball radius (inclusive).
      k: neighbours per centre (static, at most N).

    Returns:
      indices (M, k) int32 into ``points`` and mask (M, k) bool.
    """
    dist = jnp.sum((centres[:, None, :] - points[None, :, :3]) ** 2, axis=-1)  # (M, N)
    within = valid.astype(bool)[None, :] & (dist <= radius**2)
    score, indices = lax.top_k(jnp.where(within, -dist, -jnp.inf), k)
    mask = score > -jnp.inf
    indices = jnp.where(mask, indices, indices[:, :1]).astype(jnp.int32)
    return indices, mask


def _masked_max(values: Array, mask: Array, axis: int) -> Array:
    """Max over ``axis`` of the entries where ``mask``; 0 where none is."""
    pooled = jnp.max(jnp.where(mask[..., None], values, -jnp.inf), axis=axis)
    return jnp.where(jnp.any(mask, axis=axis)[..., None], pooled, 0.0)


class SharedMLP(nn.Module):
    """Dense + ReLU layers applied to the last axis."""

    widths: tuple[int, ...]

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for width in self.widths:
            x = nn.relu(nn.Dense(width)(x))
        return x


class SetAbstraction(nn.Module):
    """FPS centres, ball-query groups, shared MLP on (relative xyz / radius, features), max."""

    config: SetAbstractionConfig

    @nn.compact
    def __call__(
        self, xyz: Array, features: Array | None, valid: Array
    ) -> tuple[Array, Array, Array]:
        """Maps (N, 3), (N, C) or None, (N,) to centres (M, 3), features (M, C'), valid (M,)."""
        cfg = self.config
        centre_index = farthest_point_sampling(xyz, valid, cfg.num_centres)
        centres = xyz[centre_index]
        # Repeated picks (fewer valid points than centres) are marked invalid.
        centre_valid = jnp.arange(cfg.num_centres) < jnp.sum(valid)
        group, mask = ball_query(xyz, valid, centres, cfg.radius, cfg.k)
        grouped = (xyz[group] - centres[:, None, :]) / cfg.radius  # (M, k, 3)
        if features is not None:
            grouped = jnp.concatenate([grouped, features[group]], axis=-1)
        hidden = SharedMLP(cfg.widths)(grouped)
        mask = mask & centre_valid[:, None]
        return centres, _masked_max(hidden, mask, axis=1), centre_valid


class GlobalSetAbstraction(nn.Module):
    """Shared MLP on (xyz, features) of all valid points, then max-pool to one vector."""

    widths: tuple[int, ...]

    @nn.compact
    def __call__(self, xyz: Array, features: Array, valid: Array) -> Array:
        """Maps (N, 3), (N, C), (N,) to (C',)."""
        hidden = SharedMLP(self.widths)(jnp.concatenate([xyz, features], axis=-1))
        return _masked_max(hidden, valid, axis=0)


def normalise_cloud(points: Array, valid: Array) -> tuple[Array, Array]:
    """Centres the valid points on their centroid and scales them into the unit ball.

    Args:
      points: (N, 3) coordinates.
      valid: (N,) bool mask.

    Returns:
      normalised (N, 3) (invalid points at the origin) and scale, a scalar: the largest
      distance of a valid point from the centroid (at least 1e-6).
    """
    valid = valid.astype(bool)[:, None]
    count = jnp.maximum(jnp.sum(valid), 1)
    centroid = jnp.sum(jnp.where(valid, points, 0.0), axis=0) / count
    centred = jnp.where(valid, points - centroid, 0.0)
    scale = jnp.maximum(jnp.sqrt(jnp.max(jnp.sum(centred**2, axis=-1))), _MIN_SCALE)
    return centred / scale, scale


class PointNet2Encoder(nn.Module):
    """PointNet++ encoder of one entity cloud (N, 3) + mask (N,) -> unit embedding (E,)."""

    config: EncoderConfig

    @nn.compact
    def __call__(self, points: Array, valid: Array) -> Array:
        cfg = self.config
        xyz, scale = normalise_cloud(points.astype(jnp.float32), valid)
        xyz, features, valid = SetAbstraction(cfg.sa1, name="sa1")(xyz, None, valid)
        xyz, features, valid = SetAbstraction(cfg.sa2, name="sa2")(xyz, features, valid)
        hidden = GlobalSetAbstraction(cfg.global_widths, name="global_sa")(xyz, features, valid)
        hidden = jnp.concatenate([hidden, jnp.log(scale)[None]])
        for i, width in enumerate(cfg.head_widths):
            hidden = nn.relu(nn.Dense(width, name=f"head_{i}")(hidden))
        embedding = nn.Dense(cfg.embed_dim, name="embed")(hidden)
        return embedding / jnp.maximum(jnp.linalg.norm(embedding), 1e-12)


@functools.partial(jax.jit, static_argnums=(0,))
def _init(config: EncoderConfig, key: Array) -> Params:
    points = jnp.zeros((config.num_points, 3), jnp.float32)
    valid = jnp.ones((config.num_points,), bool)
    return PointNet2Encoder(config).init(key, points, valid)["params"]


def init_encoder(config: EncoderConfig, seed: int = 0) -> Params:
    """Initial parameters (the "params" collection) of the encoder built from ``config``."""
    return _init(config, jax.random.PRNGKey(seed))


def abstract_params(config: EncoderConfig) -> Params:
    """The parameter tree's shapes and dtypes (``jax.ShapeDtypeStruct``), computed without FLOPs."""
    return jax.eval_shape(functools.partial(_init, config), jax.random.PRNGKey(0))


def param_count(config: EncoderConfig) -> int:
    """Number of scalar parameters of the encoder built from ``config``."""
    return sum(leaf.size for leaf in jax.tree.leaves(abstract_params(config)))


def _encode_one(params: Params, config: EncoderConfig, points: Array, valid: Array) -> Array:
    if points.shape != (config.num_points, 3) or valid.shape != (config.num_points,):
        raise ValueError(
            f"The encoder takes points ({config.num_points}, 3) and valid "
            f"({config.num_points},), got {points.shape} and {valid.shape}; "
            "use resample_points first."
        )
    return PointNet2Encoder(config).apply({"params": params}, points, valid)


@functools.partial(jax.jit, static_argnums=(1,))
def encode(params: Params, config: EncoderConfig, points: Array, valid: Array) -> Array:
    """Embeds one entity cloud.

    Args:
      params: encoder parameters (``init_encoder`` or ``load_encoder``).
      config: the network's config (static).
      points: (num_points, 3) coordinates, metres.
      valid: (num_points,) bool mask.

    Returns:
      (embed_dim,) unit-norm embedding.
    """
    return _encode_one(params, config, points, valid)


@functools.partial(jax.jit, static_argnums=(1,))
def encode_batch(params: Params, config: EncoderConfig, points: Array, valid: Array) -> Array:
    """Embeds a batch of entity clouds, points (B, num_points, 3), valid (B, num_points).

    Returns:
      (B, embed_dim) unit-norm embeddings; one compilation per batch shape.
    """
    return jax.vmap(lambda p, v: _encode_one(params, config, p, v))(points, valid)


@functools.partial(jax.jit, static_argnums=(2,))
def resample_points(
    points: Array, valid: Array, num_points: int, key: Array | None = None
) -> tuple[Array, Array]:
    """Brings an entity of any number of points to exactly ``num_points`` by FPS.

    FPS starts at point 0 (or the first valid point) when ``key`` is None, else at a
    uniformly random valid point. With fewer valid points than ``num_points`` every valid
    point is kept once, marked valid, and the remaining slots repeat them (see
    ``farthest_point_sampling``) marked invalid, so centroids are not biased.

    Args:
      points: (N, D) points; FPS uses the first three columns, all columns are gathered.
      valid: (N,) bool mask.
      num_points: output size (static).
      key: optional PRNG key for the start point.

    Returns:
      points (num_points, D) and valid (num_points,) bool.
    """
    valid = valid.astype(bool)
    start = 0
    if key is not None:
        start = jax.random.categorical(key, jnp.where(valid, 0.0, -jnp.inf))
    indices = farthest_point_sampling(points, valid, num_points, start)
    kept = (jnp.arange(num_points) < jnp.sum(valid)) & valid[indices]
    return points[indices], kept
