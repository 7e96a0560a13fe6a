"""A learned per-pixel visual feature extractor: a small fully-convolutional Flax CNN.

It stands beside the fixed HSV histogram (``features.hsv_histogram``, kind ``"hsv_hist"``) and
is registered with ``features.register_extractor`` under kind ``"learned_cnn"`` when this
module is imported, so ``features.pixel_features(rgb, FeatureConfig(kind="learned_cnn"),
params)`` gives its features (inside ``jax.jit`` and ``jax.vmap`` too).

Network: the input pixel is ``rgb / 255 - 0.5`` and, with ``chroma_input``, its chromaticity
``rgb / (r + g + b)`` (a brightness gain does not change it) minus 1/3; then ``len(widths)``
convolutions (kernel ``kernel_sizes[i]``, dilation ``dilations[i]``, "SAME" zero padding,
ReLU) and a 1x1 convolution to ``feature_dim`` channels; every pixel's vector is
L2-normalised. Strides are 1, so the output has the frame's size, (H, W, F) float32. The
default (three 3x3 convolutions of 24 channels, dilations 1, 2, 1) sees 9 x 9 pixels and has
12,536 weights.

The ``params`` an extractor call takes is a :class:`VisualParams` ``(config, weights)``: the
network config (a pytree with no leaves, so jit treats it as static) and the Flax "params"
collection. ``FeatureConfig`` has no field for the learned dimension, so the registered
``dim`` of ``"learned_cnn"`` is the constant ``LEARNED_DIM`` (32, the HSV feature's
dimension); the extractor raises at trace time when the params' ``feature_dim`` differs.
``register_learned_kind`` registers the same extractor under another kind and dimension.

A checkpoint folder (``save_visual_encoder`` / ``load_visual_encoder``) holds::

    visual_encoder_config.json   VisualEncoderConfig.to_dict(), exactly its fields
    checkpoint/                  orbax StandardCheckpointer tree of the weights
    visual_encoder_metrics.json  optional: metrics given to save_visual_encoder

Every failure to load is a ``VisualEncoderCheckpointError`` with one sentence naming the
path; nothing is unpickled.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import Array

from cavr_jax import encoder_io, features

__all__ = [
    "CHECKPOINT_DIR",
    "CONFIG_FILE",
    "ENCODER_SUBDIR",
    "KIND",
    "LEARNED_DIM",
    "METRICS_FILE",
    "VisualEncoderCheckpointError",
    "VisualEncoderConfig",
    "VisualParams",
    "VisualCNN",
    "abstract_weights",
    "embed_masked",
    "encode_frames",
    "init_visual_encoder",
    "learned_cnn_features",
    "load_visual_encoder",
    "param_count",
    "register_learned_kind",
    "save_visual_encoder",
]

KIND = "learned_cnn"
LEARNED_DIM = 32  # the dimension registered for KIND (the HSV feature's 12 * 2 + 8)
CONFIG_FILE = "visual_encoder_config.json"
CHECKPOINT_DIR = encoder_io.CHECKPOINT_DIR
METRICS_FILE = "visual_encoder_metrics.json"
ENCODER_SUBDIR = encoder_io.ENCODER_SUBDIR

Weights = Any  # the Flax "params" collection of VisualCNN


def _positive_ints(name: str, values: Any) -> tuple[int, ...]:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise ValueError(f"{name} must be a sequence of positive ints, got {values!r}.")
    values = tuple(values)
    if any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in values):
        raise ValueError(f"{name} must hold positive ints, got {values!r}.")
    return values


@dataclasses.dataclass(frozen=True)
class VisualEncoderConfig:
    """The CNN; hashable, JSON-serialisable, and a pytree with no leaves (static under jit).

    Attributes:
      widths: output channels of the hidden convolutions (at least one).
      kernel_sizes: odd kernel side of each hidden convolution.
      dilations: dilation of each hidden convolution.
      feature_dim: output channels F (the 1x1 head).
      chroma_input: also feed each pixel's chromaticity ``rgb / (r + g + b)``.
    """

    widths: tuple[int, ...] = (24, 24, 24)
    kernel_sizes: tuple[int, ...] = (3, 3, 3)
    dilations: tuple[int, ...] = (1, 2, 1)
    feature_dim: int = LEARNED_DIM
    chroma_input: bool = True

    def __post_init__(self):
        widths = _positive_ints("widths", self.widths)
        kernels = _positive_ints("kernel_sizes", self.kernel_sizes)
        dilations = _positive_ints("dilations", self.dilations)
        if not widths:
            raise ValueError("widths must hold at least one hidden convolution.")
        if not len(widths) == len(kernels) == len(dilations):
            raise ValueError(
                f"widths, kernel_sizes and dilations must have one entry per convolution, got "
                f"{len(widths)}, {len(kernels)} and {len(dilations)}."
            )
        if any(k % 2 != 1 for k in kernels):
            raise ValueError(f"kernel_sizes must be odd, got {kernels}.")
        dim = self.feature_dim
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"feature_dim must be a positive int, got {dim!r}.")
        if not isinstance(self.chroma_input, bool):
            raise ValueError(f"chroma_input must be a bool, got {self.chroma_input!r}.")
        object.__setattr__(self, "widths", widths)
        object.__setattr__(self, "kernel_sizes", kernels)
        object.__setattr__(self, "dilations", dilations)

    @property
    def receptive_field(self) -> int:
        """Side (pixels) of the square each output pixel sees."""
        return 1 + sum((k - 1) * d for k, d in zip(self.kernel_sizes, self.dilations))

    def to_dict(self) -> dict:
        """A JSON-serialisable dict (tuples become lists)."""
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f in dataclasses.fields(self) for v in [getattr(self, f.name)]}

    @classmethod
    def from_dict(cls, data: Any) -> VisualEncoderConfig:
        """Builds a config from ``to_dict`` output.

        Raises:
          ValueError or TypeError: not a dict, unknown or missing keys, or a bad value.
        """
        if not isinstance(data, dict):
            raise TypeError(f"a visual encoder config must be a JSON object, got "
                            f"{type(data).__name__}")
        fields = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(fields))
        missing = [f for f in fields if f not in data]
        if unknown or missing:
            raise ValueError(f"unknown keys {unknown} and missing keys {missing}; expected "
                             f"exactly {fields}")
        return cls(**data)


jax.tree_util.register_dataclass(
    VisualEncoderConfig, data_fields=[],
    meta_fields=["widths", "kernel_sizes", "dilations", "feature_dim", "chroma_input"],
)


class VisualParams(NamedTuple):
    """What the ``learned_cnn`` extractor takes as ``params``: the config (static) and the
    weights (the Flax "params" collection)."""

    config: VisualEncoderConfig
    weights: Weights


class VisualCNN(nn.Module):
    """Frames (N, H, W, 3) float in [0, 1] to unit per-pixel features (N, H, W, F)."""

    config: VisualEncoderConfig

    @nn.compact
    def __call__(self, x: Array) -> Array:
        cfg = self.config
        inputs = [x - 0.5]
        if cfg.chroma_input:
            total = jnp.sum(x, axis=-1, keepdims=True)
            inputs.append(x / jnp.maximum(total, 1e-2) - 1.0 / 3.0)
        h = jnp.concatenate(inputs, axis=-1)
        for i, (width, k, d) in enumerate(zip(cfg.widths, cfg.kernel_sizes, cfg.dilations)):
            h = nn.relu(nn.Conv(width, (k, k), kernel_dilation=(d, d), padding="SAME",
                                name=f"conv{i}")(h))
        h = nn.Conv(cfg.feature_dim, (1, 1), name="head")(h)
        return _unit(h)


def _unit(x: Array) -> Array:
    """x / |x| over the last axis; a zero vector stays zero, with finite gradients (the
    clamp is on the squared norm, so ``sqrt`` is never differentiated at 0)."""
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), 1e-24))


def _as_float(rgb: Array) -> Array:
    """uint8 (or float in [0, 1]) frames as float32 in [0, 1]."""
    x = jnp.asarray(rgb)
    if jnp.issubdtype(x.dtype, jnp.integer):
        return x.astype(jnp.float32) / 255.0
    return x.astype(jnp.float32)


def _init(config: VisualEncoderConfig, key) -> Weights:
    return VisualCNN(config).init(key, jnp.zeros((1, 8, 8, 3), jnp.float32))["params"]


def init_visual_encoder(config: VisualEncoderConfig = VisualEncoderConfig(),
                        seed: int = 0) -> VisualParams:
    """Initial ``VisualParams`` of the network built from ``config``."""
    return VisualParams(config, _init(config, jax.random.PRNGKey(seed)))


def abstract_weights(config: VisualEncoderConfig) -> Weights:
    """The weight tree's shapes and dtypes (``jax.ShapeDtypeStruct``), computed without FLOPs."""
    return jax.eval_shape(functools.partial(_init, config), jax.random.PRNGKey(0))


def param_count(config: VisualEncoderConfig) -> int:
    """Number of scalar weights of the network built from ``config``."""
    return sum(leaf.size for leaf in jax.tree.leaves(abstract_weights(config)))


def encode_frames(params: VisualParams, rgb: Array) -> Array:
    """Per-pixel features of a batch: rgb (N, H, W, 3) uint8 -> (N, H, W, F) float32."""
    config, weights = params
    return VisualCNN(config).apply({"params": weights}, _as_float(rgb))


def embed_masked(feats: Array, mask: Array) -> Array:
    """Object embeddings: the masked mean of per-pixel features, L2-normalised.

    Args:
      feats: (..., H, W, F) per-pixel features.
      mask: (..., H, W) bool, the object's pixels.

    Returns:
      (..., F) float32 unit vectors (zero where the mask is empty).
    """
    m = mask.astype(jnp.float32)[..., None]
    return _unit(jnp.sum(feats * m, axis=(-3, -2))).astype(jnp.float32)


def _extractor(expected_dim: int):
    def extract(cfg: features.FeatureConfig, rgb: Array, params: Any) -> Array:
        if params is None:
            raise ValueError(f"feature kind {cfg.kind!r} needs params: a VisualParams "
                             "(config, weights), e.g. from load_visual_encoder.")
        config, weights = params
        if not isinstance(config, VisualEncoderConfig):
            raise TypeError(f"feature kind {cfg.kind!r} takes params (VisualEncoderConfig, "
                            f"weights), got a {type(config).__name__} first.")
        if config.feature_dim != expected_dim:
            raise ValueError(f"feature kind {cfg.kind!r} is registered with dim "
                             f"{expected_dim} but the network has feature_dim "
                             f"{config.feature_dim}; use register_learned_kind.")
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"an extractor takes one frame (H, W, 3), got {rgb.shape}.")
        return encode_frames(VisualParams(config, weights), rgb[None])[0]

    return extract


learned_cnn_features = _extractor(LEARNED_DIM)
learned_cnn_features.__doc__ = """The ``learned_cnn`` extractor: ``(cfg, rgb (H, W, 3) uint8,
params: VisualParams) -> (H, W, F)`` float32, unit per pixel (``cfg``'s HSV fields unused)."""


def register_learned_kind(kind: str, feature_dim: int) -> None:
    """Registers the CNN extractor as ``FeatureConfig(kind=kind)`` of dimension
    ``feature_dim`` (``"learned_cnn"`` is registered at import with ``LEARNED_DIM``)."""
    features.register_extractor(kind, _extractor(feature_dim), lambda cfg: feature_dim)


features.register_extractor(KIND, learned_cnn_features, lambda cfg: LEARNED_DIM)


# ----------------------------------------------------------------------------- checkpoints
class VisualEncoderCheckpointError(ValueError):
    """A visual encoder checkpoint is missing, foreign, truncated or does not fit its config."""


FORMAT = encoder_io.CheckpointFormat("visual encoder", CONFIG_FILE, METRICS_FILE,
                                     VisualEncoderConfig, abstract_weights,
                                     VisualEncoderCheckpointError)


def save_visual_encoder(path: str | os.PathLike, params: VisualParams | Weights,
                        config: VisualEncoderConfig | None = None, metrics: dict | None = None,
                        step: int = 0) -> Path:
    """Saves the weights, the config JSON and optional metrics into the folder ``path``
    (``encoder_io.save_checkpoint``: written to a temporary name and renamed).

    Args:
      path: the encoder folder (created if needed).
      params: a VisualParams, or the bare weight tree.
      config: the network's config (default: ``params.config``; it must equal it).
      metrics: optional JSON-serialisable dict, written to ``visual_encoder_metrics.json``.
      step: training step, kept in the checkpoint's custom metadata.

    Returns:
      The folder as an absolute Path.
    """
    directory = Path(path).absolute()
    if isinstance(params, VisualParams):
        if config is not None and config != params.config:
            raise VisualEncoderCheckpointError(
                f"The config given to save into {directory} differs from the params' config.")
        config, weights = params
    else:
        weights = params
    return encoder_io.save_checkpoint(FORMAT, directory, weights, config, metrics, step)


def load_visual_encoder(path: str | os.PathLike) -> VisualParams:
    """Loads a visual encoder saved by ``save_visual_encoder``.

    Args:
      path: an encoder folder, or a run folder holding one at ``path/encoder/``.

    Returns:
      VisualParams (config, weights on the default device).

    Raises:
      VisualEncoderCheckpointError: one sentence naming the path, when the folder is missing
        or foreign, its config JSON is absent or bad, the checkpoint is missing, truncated or
        corrupted, or its weights do not fit the network of the config.
    """
    return VisualParams(*encoder_io.load_checkpoint(FORMAT, path))
