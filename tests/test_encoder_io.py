"""Encoder checkpoints: round trip through orbax + JSON, and one-sentence load errors."""

import json
import re
import shutil

import jax
import numpy as np
import pytest

from cavr_jax.encoder_io import EncoderCheckpointError, init_encoder, load_encoder, save_encoder
from cavr_jax.pointnet2 import encode_batch

# When orbax fails on a damaged checkpoint, tensorstore may later call back into the asyncio
# loop orbax has closed; Python reports that as an unraisable "Event loop is closed" in
# whichever test runs then. It is orbax's, harmless, and not what these tests check.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

from tiny_encoder import TINY  # noqa: E402


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A tiny encoder saved once; tests copy it before damaging it."""
    directory = tmp_path_factory.mktemp("saved") / "encoder"
    params = init_encoder(TINY, seed=3)
    save_encoder(directory, params, TINY, metrics={"test/pair_accuracy": 0.5}, step=7)
    return directory, params


@pytest.fixture
def copy(saved, tmp_path):
    directory = tmp_path / "encoder"
    shutil.copytree(saved[0], directory)
    return directory


def assert_one_sentence_error(path, naming=None):
    with pytest.raises(EncoderCheckpointError) as info:
        load_encoder(path)
    message = str(info.value)
    assert isinstance(info.value, ValueError)
    assert "\n" not in message and message.endswith(".")
    assert len(re.findall(r"[.!?](\s|$)", message)) == 1, message  # exactly one sentence
    assert str(naming or path) in message, message
    return message


def test_round_trip_gives_identical_embeddings(saved):
    directory, params = saved
    config, loaded = load_encoder(directory)
    assert config == TINY
    assert jax.tree.structure(loaded) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    points = jax.random.normal(jax.random.PRNGKey(0), (2, TINY.num_points, 3))
    valid = np.ones((2, TINY.num_points), bool)
    # Host copies of both trees share one compiled program; the embeddings must be identical.
    on_host = lambda tree: jax.tree.map(np.asarray, tree)
    np.testing.assert_array_equal(
        encode_batch(on_host(loaded), config, points, valid),
        encode_batch(on_host(params), TINY, points, valid),
    )
    assert json.loads((directory / "encoder_metrics.json").read_text()) == {
        "test/pair_accuracy": 0.5
    }
    assert json.loads((directory / "encoder_config.json").read_text()) == TINY.to_dict()
    assert not [p for p in directory.iterdir() if p.name.startswith(".")]  # no leftovers


def test_load_from_run_folder_and_overwrite(tmp_path):
    params = init_encoder(TINY, seed=1)
    save_encoder(tmp_path / "run" / "encoder", init_encoder(TINY, seed=0), TINY)
    save_encoder(tmp_path / "run" / "encoder", params, TINY, step=2)  # replaces the first
    config, loaded = load_encoder(tmp_path / "run")
    assert config == TINY
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not (tmp_path / "run" / "encoder" / "encoder_metrics.json").exists()


def test_missing_path(tmp_path):
    assert_one_sentence_error(tmp_path / "nowhere")


def test_not_a_checkpoint_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("not an encoder")
    (tmp_path / "encoder").mkdir()
    assert_one_sentence_error(tmp_path)


def test_missing_checkpoint_folder(copy):
    shutil.rmtree(copy / "checkpoint")
    assert "checkpoint" in assert_one_sentence_error(copy)


def test_truncated_checkpoint(copy):
    files = [p for p in (copy / "checkpoint").rglob("*") if p.is_file()]
    for path in files:  # halve every file: data, manifests and metadata
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert "truncated or corrupted" in assert_one_sentence_error(copy, copy / "checkpoint")


def test_truncated_data_files_only(copy):
    data = [p for p in (copy / "checkpoint").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert data  # orbax's OCDBT layout keeps array chunks in d/ folders
    for path in data:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert "truncated or corrupted" in assert_one_sentence_error(copy, copy / "checkpoint")


def test_emptied_checkpoint_folder(copy):
    shutil.rmtree(copy / "checkpoint")
    (copy / "checkpoint").mkdir()
    assert "truncated or corrupted" in assert_one_sentence_error(copy, copy / "checkpoint")


def test_config_that_does_not_fit_the_params(copy):
    data = TINY.to_dict() | {"embed_dim": 16}
    (copy / "encoder_config.json").write_text(json.dumps(data))
    message = assert_one_sentence_error(copy, copy / "checkpoint")
    assert "'embed/bias' has shape (8,)" in message and "needs (16,)" in message


def test_config_with_unknown_or_bad_fields(copy):
    config_path = copy / "encoder_config.json"
    config_path.write_text(json.dumps(TINY.to_dict() | {"depth": 3}))
    assert "depth" in assert_one_sentence_error(copy, config_path)
    config_path.write_text(json.dumps(TINY.to_dict() | {"embed_dim": "wide"}))
    assert "embed_dim" in assert_one_sentence_error(copy, config_path)
    config_path.write_text(json.dumps([1, 2, 3]))
    assert_one_sentence_error(copy, config_path)


def test_garbage_config_json(copy):
    (copy / "encoder_config.json").write_text("{not json at all")
    assert "JSON" in assert_one_sentence_error(copy, copy / "encoder_config.json")


def test_save_refuses_params_that_do_not_fit(saved, tmp_path):
    params = jax.tree.map(np.asarray, saved[1])
    params["embed"]["kernel"] = np.zeros((16, 4), np.float32)
    with pytest.raises(EncoderCheckpointError, match="'embed/kernel' has shape"):
        save_encoder(tmp_path / "enc", params, TINY)
    assert not (tmp_path / "enc" / "checkpoint").exists()
