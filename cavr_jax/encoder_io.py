"""Encoder checkpoints: orbax parameters with the JSON config that rebuilds the network.

An encoder directory holds::

    encoder_config.json    EncoderConfig.to_dict(), exactly its fields
    checkpoint/            orbax StandardCheckpointer tree of the "params" collection
    encoder_metrics.json   optional: metrics given to save_encoder

The training step is kept in the orbax checkpoint's custom metadata (``{"step": step}``).
``load_encoder`` takes such a directory or a run folder holding one at ``<run>/encoder/``.
Every failure to load is an ``EncoderCheckpointError`` with one sentence naming the path;
nothing is unpickled.

The same folder layout serves every network shipped with a JSON config: a
``CheckpointFormat`` names its files, its config type, its abstract parameter tree and its
error class, and ``save_checkpoint`` / ``load_checkpoint`` do the work
(``cavr_jax.visual_encoder`` keeps its CNN this way).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from cavr_jax.atomic import write_json_atomic
from cavr_jax.pointnet2 import EncoderConfig, Params, abstract_params, init_encoder

__all__ = [
    "CHECKPOINT_DIR",
    "CONFIG_FILE",
    "ENCODER_FORMAT",
    "CheckpointFormat",
    "ENCODER_SUBDIR",
    "METRICS_FILE",
    "EncoderCheckpointError",
    "init_encoder",
    "load_checkpoint",
    "load_encoder",
    "save_checkpoint",
    "save_encoder",
]

CONFIG_FILE = "encoder_config.json"
CHECKPOINT_DIR = "checkpoint"
METRICS_FILE = "encoder_metrics.json"
ENCODER_SUBDIR = "encoder"


class EncoderCheckpointError(ValueError):
    """An encoder checkpoint is missing, incomplete, corrupted or does not fit its config."""


@dataclasses.dataclass(frozen=True)
class CheckpointFormat:
    """One kind of network folder: what it is called in messages, its JSON file names, its
    config type (``to_dict`` / ``from_dict``), ``abstract(config)`` (the parameter tree's
    shapes and dtypes) and the error class of a failed load or save."""

    what: str
    config_file: str
    metrics_file: str
    config_type: type
    abstract: Callable[[Any], Any]
    error: type = EncoderCheckpointError


ENCODER_FORMAT = CheckpointFormat("encoder", CONFIG_FILE, METRICS_FILE, EncoderConfig,
                                  abstract_params, EncoderCheckpointError)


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
    return save_checkpoint(ENCODER_FORMAT, directory, params, config, metrics, step)


def save_checkpoint(fmt: CheckpointFormat, directory: str | os.PathLike, params, config,
                    metrics: dict | None = None, step: int = 0) -> Path:
    """``save_encoder`` for a network of format ``fmt``."""
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    _check_params(fmt, directory, params, config)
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
    write_json_atomic(directory / fmt.config_file, config.to_dict())
    if metrics is not None:
        write_json_atomic(directory / fmt.metrics_file, metrics)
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


def _resolve(fmt: CheckpointFormat, path: Path) -> Path:
    """The network's directory for ``path``: ``path`` itself or ``path/encoder``."""
    err, what, config = fmt.error, fmt.what, fmt.config_file
    if not path.exists():
        raise err(f"No {what} checkpoint at {path}: the path does not exist.")
    if not path.is_dir():
        raise err(f"No {what} checkpoint at {path}: it is not a folder.")
    if (path / config).exists() or (path / CHECKPOINT_DIR).exists():
        return path
    if (path / ENCODER_SUBDIR / config).exists():
        return path / ENCODER_SUBDIR
    raise err(f"No {what} checkpoint at {path}: neither it nor {path / ENCODER_SUBDIR} "
              f"holds {config}.")


def _read_config(fmt: CheckpointFormat, directory: Path):
    config_path = directory / fmt.config_file
    if not config_path.is_file():
        raise fmt.error(f"The {fmt.what} folder {directory} has no {fmt.config_file}.")
    try:
        data = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise fmt.error(
            f"The {fmt.what} config {config_path} is not readable JSON ({_brief(err)})."
        ) from None
    name = fmt.config_type.__name__
    article = "an" if name[0] in "AEIOU" else "a"
    try:
        return fmt.config_type.from_dict(data)
    except (TypeError, ValueError, AttributeError) as err:
        raise fmt.error(
            f"The {fmt.what} config {config_path} does not describe {article} {name} "
            f"({_brief(err)})."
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


def _compare(fmt: CheckpointFormat, where: str, found: dict, expected: dict) -> None:
    """Raises one sentence naming the first structural or shape difference."""
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    if missing or extra:
        name, side = (missing[0], "lacks") if missing else (extra[0], "has the unexpected")
        raise fmt.error(
            f"The parameters of {where} do not fit the network of its config: "
            f"the tree {side} parameter '{name}'."
        )
    for name, shape in expected.items():
        if found[name] != shape:
            raise fmt.error(
                f"The parameters of {where} do not fit the network of its config: "
                f"'{name}' has shape {found[name]} but the network needs {shape}."
            )


def _check_params(fmt: CheckpointFormat, directory: Path, params, config) -> None:
    if not isinstance(config, fmt.config_type):
        raise fmt.error(f"Saving into {directory} needs {fmt.config_type.__name__}, got "
                        f"{type(config).__name__}.")
    try:
        found = _shape_table(params)
    except Exception as err:  # noqa: BLE001 - anything not a tree of arrays
        raise fmt.error(
            f"The parameters to save into {directory} are not a tree of arrays ({_brief(err)})."
        ) from None
    _compare(fmt, f"the {fmt.what} saved into {directory}", found,
             _shape_table(fmt.abstract(config)))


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
    return load_checkpoint(ENCODER_FORMAT, path)


def load_checkpoint(fmt: CheckpointFormat, path: str | os.PathLike) -> tuple[Any, Any]:
    """``load_encoder`` for a network of format ``fmt``: (config, params); failures raise
    ``fmt.error``."""
    err_type = fmt.error
    directory = _resolve(fmt, Path(path).absolute())
    config = _read_config(fmt, directory)
    checkpoint = directory / CHECKPOINT_DIR
    if not checkpoint.is_dir():
        raise err_type(f"The {fmt.what} folder {directory} has no {CHECKPOINT_DIR}/.")
    expected = fmt.abstract(config)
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
            raise err_type(
                f"The checkpoint {checkpoint} is truncated or corrupted: orbax cannot read its "
                f"metadata ({type(err).__name__})."
            ) from None
        if tree is None:
            raise err_type(
                f"The checkpoint {checkpoint} is truncated or corrupted: it has no readable "
                "tree metadata."
            )
        _compare(fmt, f"the checkpoint {checkpoint}", _shape_table(tree),
                 _shape_table(expected))
        try:
            params = checkpointer.restore(checkpoint, target)
        except Exception as err:  # noqa: BLE001 - orbax/tensorstore raise many kinds
            raise err_type(
                f"The checkpoint {checkpoint} is truncated or corrupted: orbax cannot restore "
                f"it ({type(err).__name__})."
            ) from None
    bad = [name for name, leaf in _leaves(params) if not bool(jnp.all(jnp.isfinite(leaf)))]
    if bad:
        raise err_type(
            f"The checkpoint {checkpoint} is corrupted: parameter '{bad[0]}' is not finite."
        )
    return config, params
