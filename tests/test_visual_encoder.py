"""The learned visual extractor: the CNN as a registered feature kind, its rendered pair data,
a tiny training run, and its checkpoints (round trip and one-sentence load errors)."""

import json
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax import features
from cavr_jax.visual_encoder import (
    KIND,
    LEARNED_DIM,
    VisualEncoderCheckpointError,
    VisualEncoderConfig,
    VisualParams,
    embed_masked,
    encode_frames,
    init_visual_encoder,
    load_visual_encoder,
    register_learned_kind,
    save_visual_encoder,
)
from envs.objects import NUM_FAMILIES
from train import train_visual_encoder as tve
from train.pairs import same_family_negative
from train.visual_pairs import VisualViewConfig, make_split

# orbax failing on a damaged checkpoint may leave tensorstore calling back into a closed
# asyncio loop (an unraisable "Event loop is closed"); harmless, as in test_encoder_io.py.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

TINY = VisualEncoderConfig(widths=(8,), kernel_sizes=(3,), dilations=(1,))
VIEWS = VisualViewConfig(resolution=16, chunk=128)
CFG = features.FeatureConfig(kind=KIND)


def frames(n, size=12, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.integers(0, 256, (n, size, size, 3)), jnp.uint8)


@pytest.fixture(scope="module")
def split():
    return make_split("test", 60, 3, VIEWS)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("visual_run")
    metrics = tve.train_and_evaluate(out, pairs=330, epochs=3, seed=0, batch_size=30,
                                     config=TINY, progress=False, views=VIEWS,
                                     learning_rate=3e-3)
    return out, metrics


def test_extractor_shape_dtype_and_unit_norm():
    params = init_visual_encoder(TINY, seed=1)
    assert features.feature_dim(CFG) == CFG.dim == LEARNED_DIM == TINY.feature_dim
    f = features.pixel_features(frames(1)[0], CFG, params)
    assert f.shape == (12, 12, LEARNED_DIM) and f.dtype == jnp.float32
    np.testing.assert_allclose(np.linalg.norm(np.asarray(f), axis=-1), 1.0, atol=1e-5)
    # fully convolutional: another frame size, and features that depend on the pixels
    g = features.pixel_features(frames(1, size=9, seed=2)[0], CFG, params)
    assert g.shape == (9, 9, LEARNED_DIM)
    assert np.std(np.asarray(f), axis=(0, 1)).max() > 1e-3


def test_extractor_under_jit_and_vmap():
    params = init_visual_encoder(TINY, seed=1)
    rgb = frames(3)
    eager = np.stack([np.asarray(features.pixel_features(x, CFG, params)) for x in rgb])
    jitted = jax.jit(lambda r, p: features.pixel_features(r, CFG, p))
    np.testing.assert_allclose(np.asarray(jitted(rgb[1], params)), eager[1], atol=1e-5)
    vmapped = jax.jit(jax.vmap(lambda r: features.pixel_features(r, CFG, params)))(rgb)
    np.testing.assert_allclose(np.asarray(vmapped), eager, atol=1e-5)
    batched = features.batch_pixel_features(rgb, CFG, params)
    np.testing.assert_allclose(np.asarray(batched), eager, atol=1e-5)
    # a plain (config, weights) tuple works too (the config is a pytree with no leaves)
    as_tuple = jitted(rgb[1], (params.config, params.weights))
    np.testing.assert_allclose(np.asarray(as_tuple), eager[1], atol=1e-5)


def test_extractor_checks_its_params():
    with pytest.raises(ValueError, match="needs params"):
        features.pixel_features(frames(1)[0], CFG, None)
    wide = init_visual_encoder(VisualEncoderConfig(widths=(4,), kernel_sizes=(3,),
                                                   dilations=(1,), feature_dim=8))
    with pytest.raises(ValueError, match="feature_dim 8"):
        features.pixel_features(frames(1)[0], CFG, wide)
    register_learned_kind("learned_cnn_8", 8)
    cfg8 = features.FeatureConfig(kind="learned_cnn_8")
    assert cfg8.dim == 8
    assert features.pixel_features(frames(1)[0], cfg8, wide).shape == (12, 12, 8)


def test_config_round_trip_and_checks():
    assert VisualEncoderConfig.from_dict(json.loads(json.dumps(TINY.to_dict()))) == TINY
    assert hash(TINY) == hash(VisualEncoderConfig(widths=[8], kernel_sizes=[3], dilations=[1]))
    with pytest.raises(ValueError):
        VisualEncoderConfig(kernel_sizes=(2, 3, 3))
    with pytest.raises(ValueError):
        VisualEncoderConfig(widths=(8, 8))
    with pytest.raises(ValueError):
        VisualEncoderConfig.from_dict(TINY.to_dict() | {"depth": 3})


def test_embed_masked_is_the_normalised_masked_mean():
    feats = jnp.zeros((2, 2, 3)).at[0, 0].set(jnp.array([3.0, 0.0, 0.0])).at[1, 1].set(
        jnp.array([0.0, 4.0, 0.0])).at[0, 1].set(jnp.array([0.0, 0.0, 9.0]))
    mask = jnp.array([[True, False], [False, True]])
    np.testing.assert_allclose(np.asarray(embed_masked(feats, mask)), [0.6, 0.8, 0.0],
                               atol=1e-6)


def test_pairs_pattern_lookalikes_and_masks(split):
    n = len(split)
    k = np.arange(n)
    np.testing.assert_array_equal(split.label, (k % 2 == 0).astype(np.int32))
    pos, neg = split.label == 1, split.label == 0
    np.testing.assert_array_equal(split.inst_a[pos], split.inst_b[pos])
    assert np.all(split.inst_a[neg] != split.inst_b[neg])
    # three negatives in four are look-alikes: same family, same look, other instance
    np.testing.assert_array_equal(split.lookalike, same_family_negative(n, 0.75))
    pool, a, b = split.pool, split.inst_a, split.inst_b
    alike = split.lookalike
    assert np.sum(alike) == 23 and np.sum(neg) == 30
    np.testing.assert_array_equal(pool.family[a[alike]], pool.family[b[alike]])
    np.testing.assert_array_equal(pool.material[a[alike]], pool.material[b[alike]])
    np.testing.assert_array_equal(pool.texture[a[alike]], pool.texture[b[alike]])
    np.testing.assert_array_equal(pool.rgba[a[alike], 0], pool.rgba[b[alike], 0])
    assert not np.array_equal(pool.size[a[alike]], pool.size[b[alike]])  # size/detail differ
    other = neg & ~alike
    assert np.all(pool.look_set[a[other]] != pool.look_set[b[other]])
    np.testing.assert_array_equal(pool.family, (np.arange(len(pool.family)) // 3) % NUM_FAMILIES)
    # frames: uint8, object pixels in every view, two views of one instance differ
    assert split.rgb_a.dtype == np.uint8 and split.rgb_a.shape == (n, 16, 16, 3)
    assert np.all(split.mask_a.sum((1, 2)) > 0) and np.all(split.mask_b.sum((1, 2)) > 0)
    assert not np.array_equal(split.rgb_a[0], split.rgb_b[0])
    assert np.any(pool.material >= 0)  # household palette looks


def test_pairs_are_seeded(split):
    again = make_split("test", 60, 3, VIEWS)
    for name in ("rgb_a", "mask_a", "rgb_b", "mask_b", "label", "inst_a", "inst_b"):
        np.testing.assert_array_equal(getattr(again, name), getattr(split, name))
    other = make_split("train", 60, 3, VIEWS)
    assert not np.array_equal(other.pool.size, split.pool.size)  # disjoint pools


def test_hsv_baseline_scores_the_same_pairs(split):
    ev = tve.evaluate_hsv(split)
    assert ev["pairs"] == len(split)
    for key in ("auc", "auc_lookalike", "auc_other", "accuracy"):
        assert 0.0 <= ev[key] <= 1.0
    assert ev["similarity"].shape == (len(split),)
    assert np.all(ev["similarity"] <= 1.0 + 1e-6)


def test_tiny_training_lowers_the_loss_and_writes_a_loadable_run(run):
    out, metrics = run
    assert metrics["final_train_loss"] < metrics["initial_train_loss"]
    written = json.loads((out / "metrics.json").read_text())
    for key in ("test_auc", "test_auc_lookalike_negatives", "test_auc_other_negatives",
                "test_accuracy"):
        assert 0.0 <= written[key] <= 1.0
        assert written[key] == pytest.approx(metrics[key])
    assert set(written["hsv_baseline"]) >= {"auc", "auc_lookalike_negatives",
                                            "auc_other_negatives", "accuracy"}
    assert written["test_pairs"] == 30 and written["train_pairs"] == 300
    assert json.loads((out / "config.json").read_text())["encoder"] == TINY.to_dict()
    params = load_visual_encoder(out)  # the run folder holds it at encoder/
    assert params.config == TINY
    test = tve.load_or_make_pairs(out / "pairs.npz", 330, 0, VIEWS)["test"]
    assert tve.evaluate(params, test)["auc"] == pytest.approx(metrics["test_auc"], abs=1e-9)


def test_cli_rejects_bad_values_with_one_sentence(tmp_path, capsys):
    for argv in (["--epochs", "0"], ["--pairs", "abc"], ["--pairs", "110", "--batch-size", "200"]):
        assert tve.main(["--out", str(tmp_path / "run"), "--quiet", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and err.endswith(".")
        assert len(re.findall(r"[.!?](\s|$)", err)) == 1, err
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    directory = tmp_path_factory.mktemp("saved") / "encoder"
    params = init_visual_encoder(TINY, seed=5)
    save_visual_encoder(directory, params, TINY, metrics={"auc": 0.5}, step=3)
    return directory, params


def assert_one_sentence_error(path, naming=None):
    with pytest.raises(VisualEncoderCheckpointError) as info:
        load_visual_encoder(path)
    message = str(info.value)
    assert "\n" not in message and message.endswith(".")
    assert len(re.findall(r"[.!?](\s|$)", message)) == 1, message
    assert str(naming or path) in message, message
    return message


def test_save_load_round_trip_gives_identical_features(saved):
    directory, params = saved
    loaded = load_visual_encoder(directory)
    assert isinstance(loaded, VisualParams) and loaded.config == TINY
    on_host = lambda p: VisualParams(p.config, jax.tree.map(np.asarray, p.weights))
    rgb = frames(2)
    np.testing.assert_array_equal(
        np.asarray(features.batch_pixel_features(rgb, CFG, on_host(loaded))),
        np.asarray(features.batch_pixel_features(rgb, CFG, on_host(params))))
    assert json.loads((directory / "visual_encoder_metrics.json").read_text()) == {"auc": 0.5}
    assert not [p for p in directory.iterdir() if p.name.startswith(".")]


def test_truncated_or_foreign_checkpoints_raise_one_error(saved, tmp_path):
    copy = tmp_path / "encoder"
    shutil.copytree(saved[0], copy)
    for path in [p for p in (copy / "checkpoint").rglob("*") if p.is_file()]:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert "truncated or corrupted" in assert_one_sentence_error(copy, copy / "checkpoint")
    foreign = tmp_path / "foreign"
    (foreign / "encoder").mkdir(parents=True)
    (foreign / "encoder" / "encoder_config.json").write_text("{}")  # a PointNet++ folder
    assert_one_sentence_error(foreign)
    assert_one_sentence_error(tmp_path / "nowhere")
    bad = tmp_path / "bad"
    shutil.copytree(saved[0], bad)
    (bad / "visual_encoder_config.json").write_text(json.dumps(TINY.to_dict() | {"widths": [4]}))
    assert "do not fit" in assert_one_sentence_error(bad)


def test_cli_defaults_agree_with_the_trainer():
    from eval.cli import main as M

    args = M.build_parser().parse_args(["train-visual-encoder", "--out", "x"])
    assert (args.pairs, args.epochs, args.batch_size, args.resolution) == (
        tve.DEFAULT_PAIRS, tve.DEFAULT_EPOCHS, tve.DEFAULT_BATCH, tve.DEFAULT_VIEWS.resolution)


def test_the_agent_takes_the_chosen_visual_feature(tmp_path, saved):
    """`--set visual_feature=learned`: the agent's per-pixel features are the CNN's, handed
    over as Models.visual; the default stays the HSV histogram; a missing checkpoint is one
    sentence naming the option."""
    import dataclasses

    from cavr_jax.agent import Models
    from eval import config as C
    from eval import episode as EP
    from eval.errors import UsageError

    directory, params = saved
    rgb = frames(1, 10, seed=3)[0]
    learned = EP.EpisodeConfig(visual_feature="learned")
    agent = learned.make_agent()
    assert "visual" in learned.needs() and "visual" not in EP.EpisodeConfig().needs()
    assert "visual" not in dataclasses.replace(learned, agent="null").needs()
    _, models = C.load_models(learned, None, str(directory))
    np.testing.assert_allclose(agent.features(rgb, models), encode_frames(params, rgb[None])[0],
                               atol=1e-6)
    hsv = EP.EpisodeConfig().make_agent().features(rgb, Models())
    np.testing.assert_allclose(hsv, features.hsv_histogram(features.DEFAULT_FEATURES, rgb))
    assert learned.diff().feat_dim == EP.EpisodeConfig().diff().feat_dim == LEARNED_DIM
    with pytest.raises(UsageError, match="--visual-encoder"):
        C.load_models(learned, None, str(tmp_path / "missing"))
