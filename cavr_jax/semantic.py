"""The semantic search prior (after MaSS, Trabucco et al. 2022): a small Flax CNN that
predicts, from the agent's partial maps, where objects are likely to lie.

MaSS "trains a network to search the object distribution"; here the network sees the agent's
own maps pooled to its 0.25 m lattice blocks (``block_inputs``, ``INPUT_CHANNELS`` channels:
seen, seen floor, seen obstacle, the block's closest sighting ``m_o`` clipped at
``MO_CLIP`` and scaled to [0, 1] (1 where unseen), and the share of the block's cells that
are obstacle) and gives every block the probability that an object of the room lies in it
(``object_prior``). The semantic walkthrough (``cavr_jax.exploration.semantic_step``) goes
where that prior is high among the blocks not yet seen within ``epsilon_d``.

Network: ``len(widths)`` "SAME" convolutions (kernel ``kernel_size``, dilations
``dilations``, ReLU) and a 1x1 head to one logit a block; the default (four 3x3 convolutions
of 16 channels, dilations 1, 2, 4, 1) sees 17 x 17 blocks (4.25 m) and has 7,713 weights.
It is trained by ``train.train_semantic`` (``cavr train-semantic``) on maps recorded along
walkthroughs of the generator's training rooms, against the blocks where the room's objects
lie.

A checkpoint folder (``save_semantic_model`` / ``load_semantic_model``, the format of
``cavr_jax.encoder_io``) holds ``semantic_config.json``, ``checkpoint/`` (orbax) and optional
``semantic_metrics.json``; every failure to load is a ``SemanticCheckpointError`` with one
sentence naming the path.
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

from cavr_jax import encoder_io
from cavr_jax.exploration import block_stats, pool_blocks

__all__ = ["INPUT_CHANNELS", "MO_CLIP", "SemanticCheckpointError", "SemanticConfig",
           "SemanticNet", "SemanticParams", "block_inputs", "init_semantic_model",
           "load_semantic_model", "object_logits", "object_prior", "param_count",
           "save_semantic_model"]

INPUT_CHANNELS = 5
MO_CLIP = 5.0  # m: closest-sighting distances beyond this read as this
CONFIG_FILE = "semantic_config.json"
METRICS_FILE = "semantic_metrics.json"


@dataclasses.dataclass(frozen=True)
class SemanticConfig:
    """The network; hashable, JSON-serialisable, a pytree without leaves (static under jit)."""

    widths: tuple[int, ...] = (16, 16, 16, 16)
    dilations: tuple[int, ...] = (1, 2, 4, 1)
    kernel_size: int = 3

    def __post_init__(self):
        for name in ("widths", "dilations"):
            v = getattr(self, name)
            if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__"):
                raise ValueError(f"{name} must be a sequence of positive ints, got {v!r}.")
            v = tuple(v)
            if not v or any(isinstance(x, bool) or not isinstance(x, int) or x < 1 for x in v):
                raise ValueError(f"{name} must hold at least one positive int, got {v!r}.")
            object.__setattr__(self, name, v)
        if len(self.widths) != len(self.dilations):
            raise ValueError(f"widths and dilations need one entry per convolution, got "
                             f"{len(self.widths)} and {len(self.dilations)}.")
        k = self.kernel_size
        if isinstance(k, bool) or not isinstance(k, int) or k < 1 or k % 2 != 1:
            raise ValueError(f"kernel_size must be a positive odd int, got {k!r}.")

    @property
    def receptive_field(self) -> int:
        """Side (blocks) of the square each output block sees."""
        return 1 + sum((self.kernel_size - 1) * d for d in self.dilations)

    def to_dict(self) -> dict:
        return {"widths": list(self.widths), "dilations": list(self.dilations),
                "kernel_size": self.kernel_size}

    @classmethod
    def from_dict(cls, data: Any) -> SemanticConfig:
        """From ``to_dict`` output; ValueError / TypeError for anything else."""
        if not isinstance(data, dict):
            raise TypeError(f"a semantic config must be a JSON object, got {type(data).__name__}")
        fields = [f.name for f in dataclasses.fields(cls)]
        if sorted(data) != sorted(fields):
            raise ValueError(f"expected exactly the keys {fields}, got {sorted(data)}")
        return cls(**data)


jax.tree_util.register_dataclass(SemanticConfig, data_fields=[],
                                 meta_fields=["widths", "dilations", "kernel_size"])


class SemanticParams(NamedTuple):
    """The network's config (static) and weights (the Flax "params" collection)."""

    config: SemanticConfig
    weights: Any


class SemanticNet(nn.Module):
    """Block maps (N, Lx, Ly, INPUT_CHANNELS) -> one logit a block (N, Lx, Ly)."""

    config: SemanticConfig

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = self.config
        h = x
        for i, (w, d) in enumerate(zip(c.widths, c.dilations)):
            h = nn.relu(nn.Conv(w, (c.kernel_size,) * 2, kernel_dilation=(d, d),
                                padding="SAME", name=f"conv{i}")(h))
        return nn.Conv(1, (1, 1), name="head")(h)[..., 0]


def block_inputs(m, cfg) -> Array:
    """The network's input from the agent's map (``cavr_jax.mapping.MapState``) under
    ``ExploreConfig`` ``cfg``: (Lx, Ly, INPUT_CHANNELS) float32 (see the module docstring)."""
    mo, floor, obstacle = block_stats(m, cfg)
    seen = jnp.isfinite(mo)
    near = jnp.where(seen, jnp.minimum(mo, MO_CLIP) / MO_CLIP, 1.0)
    share = pool_blocks(m.obstacle.astype(jnp.float32), cfg, jnp.mean, 0.0)
    return jnp.stack([seen, floor, obstacle, near, share], axis=-1).astype(jnp.float32)


def object_logits(params: SemanticParams, inputs: Array) -> Array:
    """Logits of a batch of block maps: (N, Lx, Ly, C) -> (N, Lx, Ly)."""
    config, weights = params
    return SemanticNet(config).apply({"params": weights}, inputs)


def object_prior(params: SemanticParams, m, cfg) -> Array:
    """P(an object lies in the block) for every lattice block of the agent's map: (Lx, Ly)."""
    return jax.nn.sigmoid(object_logits(params, block_inputs(m, cfg)[None])[0])


def _init(config: SemanticConfig, key):
    x = jnp.zeros((1, 8, 8, INPUT_CHANNELS), jnp.float32)
    return SemanticNet(config).init(key, x)["params"]


def init_semantic_model(config: SemanticConfig = SemanticConfig(), seed: int = 0
                        ) -> SemanticParams:
    """Initial ``SemanticParams`` of the network built from ``config``."""
    return SemanticParams(config, _init(config, jax.random.PRNGKey(seed)))


def abstract_weights(config: SemanticConfig):
    """The weight tree's shapes and dtypes, without FLOPs."""
    return jax.eval_shape(functools.partial(_init, config), jax.random.PRNGKey(0))


def param_count(config: SemanticConfig) -> int:
    return sum(leaf.size for leaf in jax.tree.leaves(abstract_weights(config)))


class SemanticCheckpointError(ValueError):
    """A semantic model checkpoint is missing, foreign, truncated or does not fit its config."""


FORMAT = encoder_io.CheckpointFormat("semantic model", CONFIG_FILE, METRICS_FILE,
                                     SemanticConfig, abstract_weights, SemanticCheckpointError)


def save_semantic_model(path: str | os.PathLike, params: SemanticParams,
                        metrics: dict | None = None, step: int = 0) -> Path:
    """Saves weights, config and optional metrics into the folder ``path`` (temporary name,
    then renamed). Returns the folder."""
    return encoder_io.save_checkpoint(FORMAT, Path(path).absolute(), params.weights,
                                      params.config, metrics, step)


def load_semantic_model(path: str | os.PathLike) -> SemanticParams:
    """Loads a model saved by ``save_semantic_model`` (a model folder, or a run folder holding
    one at ``path/encoder/``); ``SemanticCheckpointError`` (one sentence) on failure."""
    return SemanticParams(*encoder_io.load_checkpoint(FORMAT, path))
