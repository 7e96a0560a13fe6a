"""Encoder checkpoints: orbax parameters with the JSON config that rebuilds the network.

An encoder directory holds::

    encoder_config.json    EncoderConfig.to_dict(), exactly its fields
    checkpoint/            orbax StandardCheckpointer tree of the "params" collection
    encoder_metrics.json   optional: metrics given to save_encoder

The training step is kept in the orbax checkpoint's custom metadata (``{"step": step}``).
``load_encoder`` takes such a directory or a run folder holding one at ``<run>/encoder/``.
Every failure to load is an ``EncoderCheckpointError`` with one sentence naming the path;
nothing is unpickled.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from cavr_jax.atomic import write_json_atomic
from cavr_jax.pointnet2 import EncoderConfig, Params, abstract_params, init_encoder

__all__ = [
    "CHECKPOINT_DIR",
    "CONFIG_FILE",
    "ENCODER_SUBDIR",
    "METRICS_FILE",
    "EncoderCheckpointError",
    "init_encoder",
    "load_encoder",
    "save_encoder",
]

CONFIG_FILE = "encoder_config.json"
CHECKPOINT_DIR = "checkpoint"
METRICS_FILE = "encoder_metrics.json"
ENCODER_SUBDIR = "encoder"


class EncoderCheckpointError(ValueError):
    """An encoder checkpoint is missing, incomplete, corrupted or does not fit its config."""


def save_encoder(
    directory: str | os.PathLike,
    params: Params,
    config: EncoderConfig,
    metrics: dict | None = None,
    step: int = 0,
) -> Path:
    """Saves encoder parameters, the config JSON and optional metrics into ``directory``.

    The checkpoint is written to a temporary folder inside ``directory`` and renamed into
    place, replacing an earlier one; the JSON files are written the same way.

    Args:
      directory: encoder directory (created if needed).
      params: the encoder's "params" tree (it must fit ``config``).
      config: the network's config.
      metrics: optional JSON-serialisable dict, written to ``encoder_metrics.json``.
      step: training step, stored in the checkpoint's custom metadata.

    Returns:
      The directory as an absolute Path.
    """
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    _check_params(directory, params, config)
    staging = Path(tempfile.mkdtemp(dir=directory, prefix=".checkpoint-tmp-"))
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            checkpointer.save(staging / CHECKPOINT_DIR, params, custom_metadata={"step": step})
            checkpointer.wait_until_finished()
        final = directory / CHECKPOINT_DIR
        if final.exists():
            old = staging / "old"
            os.replace(final, old)
        os.replace(staging / CHECKPOINT_DIR, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    write_json_atomic(directory / CONFIG_FILE, config.to_dict())
    if metrics is not None:
        write_json_atomic(directory / METRICS_FILE, metrics)
    return directory


@contextlib.contextmanager
def _quiet_orbax():
    """Silences orbax's absl log lines while it probes a checkpoint that may be damaged."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _resolve(path: Path) -> Path:
    """The encoder directory for ``path``: ``path`` itself or ``path/encoder``."""
    if not path.exists():
        raise EncoderCheckpointError(f"No encoder checkpoint at {path}: the path does not exist.")
    if not path.is_dir():
        raise EncoderCheckpointError(f"No encoder checkpoint at {path}: it is not a folder.")
    if (path / CONFIG_FILE).exists() or (path / CHECKPOINT_DIR).exists():
        return path
    if (path / ENCODER_SUBDIR / CONFIG_FILE).exists():
        return path / ENCODER_SUBDIR
    raise EncoderCheckpointError(
        f"No encoder checkpoint at {path}: neither it nor {path / ENCODER_SUBDIR} "
        f"holds {CONFIG_FILE}."
    )


def _read_config(directory: Path) -> EncoderConfig:
    config_path = directory / CONFIG_FILE
    if not config_path.is_file():
        raise EncoderCheckpointError(f"The encoder folder {directory} has no {CONFIG_FILE}.")
    try:
        data = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EncoderCheckpointError(
            f"The encoder config {config_path} is not readable JSON ({_brief(err)})."
        ) from None
    try:
        return EncoderConfig.from_dict(data)
    except (TypeError, ValueError) as err:
        raise EncoderCheckpointError(
            f"The encoder config {config_path} does not describe an EncoderConfig ({_brief(err)})."
        ) from None


def _brief(err: BaseException) -> str:
    """An exception's message squeezed to one short clause (no sentence breaks)."""
    text = " ".join(str(err).split()).rstrip(".")
    text = text.replace(". ", "; ")
    return text if len(text) <= 160 else text[:157] + "..."


def _leaves(tree: Any) -> list[tuple[str, Any]]:
    """The leaves of ``tree`` with their "a/b/kernel" path names."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [
        ("/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path), leaf)
        for path, leaf in flat
    ]


def _shape_table(tree: Any) -> dict[str, tuple[int, ...]]:
    """Maps the path names of a tree of arrays or array metadata to their shapes."""
    return {
        name: tuple(int(d) for d in getattr(leaf, "shape", np.shape(leaf)))
        for name, leaf in _leaves(tree)
    }


def _compare(where: str, found: dict, expected: dict) -> None:
    """Raises one sentence naming the first structural or shape difference."""
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    if missing or extra:
        name, side = (missing[0], "lacks") if missing else (extra[0], "has the unexpected")
        raise EncoderCheckpointError(
            f"The parameters of {where} do not fit the network of its config: "
            f"the tree {side} parameter '{name}'."
        )
    for name, shape in expected.items():
        if found[name] != shape:
            raise EncoderCheckpointError(
                f"The parameters of {where} do not fit the network of its config: "
                f"'{name}' has shape {found[name]} but the network needs {shape}."
            )


def _check_params(directory: Path, params: Params, config: EncoderConfig) -> None:
    try:
        found = _shape_table(params)
    except Exception as err:  # noqa: BLE001 - anything not a tree of arrays
        raise EncoderCheckpointError(
            f"The parameters to save into {directory} are not a tree of arrays ({_brief(err)})."
        ) from None
    _compare(f"the encoder saved into {directory}", found, _shape_table(abstract_params(config)))


def load_encoder(path: str | os.PathLike) -> tuple[EncoderConfig, Params]:
    """Loads an encoder saved by ``save_encoder``.

    Args:
      path: an encoder directory, or a run folder holding one at ``path/encoder/``.

    Returns:
      (config, params), the params placed on the default device.

    Raises:
      EncoderCheckpointError: one sentence naming the path, when the folder is missing, has
        no or a bad config JSON, the checkpoint is missing, truncated or corrupted, or its
        parameters do not fit the network built from the config.
    """
    directory = _resolve(Path(path).absolute())
    config = _read_config(directory)
    checkpoint = directory / CHECKPOINT_DIR
    if not checkpoint.is_dir():
        raise EncoderCheckpointError(f"The encoder folder {directory} has no {CHECKPOINT_DIR}/.")
    expected = abstract_params(config)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), expected
    )
    with _quiet_orbax(), ocp.StandardCheckpointer() as checkpointer:
        try:
            metadata = checkpointer.metadata(checkpoint)
            item = getattr(metadata, "item_metadata", metadata)
            tree = getattr(item, "tree", item)
        except Exception as err:  # noqa: BLE001 - orbax raises many kinds
            raise EncoderCheckpointError(
                f"The checkpoint {checkpoint} is truncated or corrupted: orbax cannot read its "
                f"metadata ({type(err).__name__})."
            ) from None
        if tree is None:
            raise EncoderCheckpointError(
                f"The checkpoint {checkpoint} is truncated or corrupted: it has no readable "
                "tree metadata."
            )
        _compare(f"the checkpoint {checkpoint}", _shape_table(tree), _shape_table(expected))
        try:
            params = checkpointer.restore(checkpoint, target)
        except Exception as err:  # noqa: BLE001 - orbax/tensorstore raise many kinds
            raise EncoderCheckpointError(
                f"The checkpoint {checkpoint} is truncated or corrupted: orbax cannot restore "
                f"it ({type(err).__name__})."
            ) from None
    bad = [name for name, leaf in _leaves(params) if not bool(jnp.all(jnp.isfinite(leaf)))]
    if bad:
        raise EncoderCheckpointError(
            f"The checkpoint {checkpoint} is corrupted: parameter '{bad[0]}' is not finite."
        )
    return config, params
