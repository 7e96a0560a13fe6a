"""Encoder training: pair data, metrics, a small training run, resume, CLI and benchmark."""

import json
import re
import shutil

import numpy as np
import pytest

from cavr_jax.encoder_io import load_encoder
from cavr_jax.pointnet2 import EncoderConfig, SetAbstractionConfig
from envs.objects import NUM_FAMILIES, sample_instance
from train import bench_encoder, train_encoder
from train.metrics import accuracy_at, best_threshold, roc_auc
from train.pairs import (
    InstancePool,
    ViewConfig,
    load_or_make_pairs,
    make_pool,
    make_split,
    render_views,
    split_sizes,
)
from train.run_files import RunError

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

VIEWS = ViewConfig(num_points=32, grid=24, chunk=80)  # one compilation for all tests
TINY = EncoderConfig(
    num_points=64,
    sa1=SetAbstractionConfig(16, 0.3, 8, (16, 16, 32)),
    sa2=SetAbstractionConfig(8, 0.6, 8, (32, 32)),
    global_widths=(64,),
    head_widths=(32,),
    embed_dim=32,
)
RUN = {"pairs": 1500, "epochs": 6, "seed": 0, "batch_size": 16, "config": TINY,
       "progress": False, "views": ViewConfig(num_points=64, grid=32), "eval_every": 3}


def one_sentence(text):
    text = text.strip()
    assert "\n" not in text and text.endswith("."), text
    assert len(re.findall(r"[.!?](\s|$)", text)) == 1, text


@pytest.fixture(scope="module")
def split():
    return make_split("train", 40, 3, VIEWS)


def test_split_shapes_labels_and_partners(split):
    n, k = len(split), np.arange(40)
    assert split.points_a.shape == split.points_b.shape == (n, 32, 3)
    assert split.valid_a.shape == (n, 32) and split.valid_a.dtype == bool
    assert split.points_a.dtype == np.float32 and np.all(np.isfinite(split.points_a))
    np.testing.assert_array_equal(split.label, (k % 2 == 0).astype(np.int32))
    pos, neg = split.label == 1, split.label == 0
    np.testing.assert_array_equal(split.inst_a[pos], split.inst_b[pos])
    assert np.all(split.inst_a[neg] != split.inst_b[neg])
    fam = split.pool.family
    same = fam[split.inst_a] == fam[split.inst_b]
    assert np.all(same[k % 4 == 1]) and not np.any(same[k % 4 == 3])
    np.testing.assert_array_equal(fam, np.arange(len(fam)) % NUM_FAMILIES)
    # 20% of the valid points are deleted: at most 80% of the slots stay valid.
    assert np.all(split.valid_a.sum(1) <= int(0.8 * 32) + 1) and np.all(split.valid_a.sum(1) > 0)


def test_points_lie_on_their_instance(split):
    radius = split.pool.radius
    for pts, val, inst in ((split.points_a, split.valid_a, split.inst_a),
                           (split.points_b, split.valid_b, split.inst_b)):
        dist = np.linalg.norm(pts, axis=-1)  # instances sit at the origin
        bound = radius[inst][:, None] + 4 * np.sqrt(3) * VIEWS.noise_sigma
        assert np.all(dist[val] <= np.broadcast_to(bound, dist.shape)[val])


def test_views_are_partial_not_full_surface():
    ball = sample_instance(np.random.default_rng(0), 2)  # a sphere of radius r
    assert ball.active.tolist() == [False, False, True, False]
    r = ball.size[2, 0]
    pool = InstancePool(np.array([2]), ball.size[None].astype(np.float32),
                        ball.pos[None].astype(np.float32), np.eye(3, dtype=np.float32)[None]
                        .repeat(4, 0)[None], ball.active[None], np.array([r], np.float32))
    pts, val = render_views(pool, np.zeros(80, int), 0, 0, VIEWS)  # the fixture's shapes
    centroid = np.array([p[v].mean(0) for p, v in zip(pts, val)])
    # A full-surface sample is centred on the sphere; a depth camera sees one cap only.
    assert np.all(np.linalg.norm(centroid, axis=-1) > 0.3 * r)
    on_surface = np.abs(np.linalg.norm(pts, axis=-1) - r)[val]
    assert np.percentile(on_surface, 95) < 3 * np.sqrt(3) * 0.005


def test_generation_is_seeded(split):
    again = make_split("train", 40, 3, VIEWS)
    for name in ("points_a", "valid_a", "points_b", "valid_b", "inst_a", "inst_b"):
        np.testing.assert_array_equal(getattr(again, name), getattr(split, name))
    other = make_split("train", 40, 4, VIEWS)
    assert not np.allclose(other.pool.size, split.pool.size)
    assert not np.allclose(other.points_a, split.points_a)
    # The two views of a positive pair are independent renderings, not copies.
    pos = split.label == 1
    assert not np.allclose(split.points_a[pos], split.points_b[pos])


def test_split_sizes_and_disjoint_cached_pools(tmp_path):
    assert split_sizes(77000) == (70000, 7000)
    path = tmp_path / "pairs.npz"
    data = load_or_make_pairs(path, 44, 0, VIEWS)  # 40 + 4 pairs
    train, test = data["train"], data["test"]
    assert (len(train), len(test)) == split_sizes(44) == (40, 4)
    def rows(pool):
        return {tuple(np.round(np.concatenate([a, b]).ravel(), 6))
                for a, b in zip(pool.size, pool.pos)}

    assert not rows(train.pool) & rows(test.pool)  # no instance in both splits
    assert len(rows(test.pool)) == len(test.pool.family)
    stamp = path.stat().st_mtime_ns
    cached = load_or_make_pairs(path, 44, 0, VIEWS)  # read back, not regenerated
    assert path.stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(cached["test"].points_b, test.points_b)
    assert make_pool(30, 0, 1).size.shape == (30, 4, 3)


def test_metrics_match_reference_definitions():
    labels = np.array([1, 0, 1, 1, 0, 0, 1, 0])
    scores = np.array([0.9, 0.8, 0.8, 0.3, 0.2, 0.5, 0.7, 0.1])
    pos, neg = scores[labels == 1], scores[labels == 0]
    pairs = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    assert roc_auc(scores, labels) == pytest.approx(pairs / (pos.size * neg.size))
    acc, thr = best_threshold(scores, labels)
    brute = max(np.mean((scores >= t) == labels) for t in np.append(scores, np.inf))
    assert acc == pytest.approx(brute) and accuracy_at(scores, labels, thr) == pytest.approx(acc)
    rng = np.random.default_rng(0)
    y = rng.integers(0, 2, 300)
    s = np.round(rng.normal(size=300) + y, 1)  # many ties
    sp, sn = s[y == 1], s[y == 0]
    brute = ((sp[:, None] > sn[None]).sum() + 0.5 * (sp[:, None] == sn[None]).sum())
    assert roc_auc(s, y) == pytest.approx(brute / (sp.size * sn.size))
    assert np.isnan(roc_auc([0.1, 0.2], [1, 1]))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "encoder_run"
    return out, train_encoder.train_and_evaluate(out, **RUN)


def test_small_training_beats_chance(trained):
    out, metrics = trained
    assert metrics["complete"] and metrics["epochs_done"] == 6
    assert metrics["test_pairs"] == split_sizes(1500)[1] == 136
    # Measured on CPU: seed 0 AUC 0.741, other-family AUC 0.893, accuracy 0.713; seeds 0-4
    # AUC 0.683-0.748, other-family 0.855-0.919, accuracy 0.676-0.713.
    assert metrics["test_auc"] > 0.62
    assert metrics["test_auc_other_family_negatives"] > 0.8
    assert metrics["test_accuracy"] > 0.6
    assert metrics["loss_per_epoch"][-1] < metrics["loss_per_epoch"][0]
    assert json.loads((out / "metrics.json").read_text()) == metrics
    assert json.loads((out / "config.json").read_text())["encoder"] == TINY.to_dict()
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config, _ = load_encoder(out)
    assert config == TINY


def test_resume_after_interruption_reproduces_the_run(trained, tmp_path):
    out, metrics = trained
    other = tmp_path / "resumed"
    other.mkdir()
    shutil.copy(out / "pairs.npz", other / "pairs.npz")  # the cache saves regeneration
    part = train_encoder.train_and_evaluate(other, **RUN, max_epochs_this_call=4)
    assert not part["complete"] and part["epochs_done"] == 4
    done = train_encoder.train_and_evaluate(other, **RUN)
    strip = lambda m: {k: v for k, v in m.items() if k != "timing"}
    assert strip(done) == strip(metrics)
    with pytest.raises(RunError) as info:
        train_encoder.train_and_evaluate(other, **{**RUN, "seed": 1})
    one_sentence(str(info.value))


def test_cli_rejects_bad_values(tmp_path, capsys):
    from eval.cli.main import main

    assert main(["train-encoder", "--out", str(tmp_path / "r"), "--pairs", "5"]) == 2
    err = capsys.readouterr().err
    assert "cavr train-encoder: --pairs must be at least 100, got 5." in err
    one_sentence(err)
    (tmp_path / "file").write_text("x")
    assert main(["train-encoder", "--out", str(tmp_path / "file")]) == 2
    one_sentence(capsys.readouterr().err)
    assert main(["train-encoder", "--out", str(tmp_path), "--epochs", "zero"]) == 2
    one_sentence(capsys.readouterr().err)
    assert main(["bench", "encoder", "--batch", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cavr bench encoder: --batch must be")
    one_sentence(err)
    assert main(["bench", "encoder", "--json", str(tmp_path)]) == 2  # a folder
    one_sentence(capsys.readouterr().err)
    assert not (tmp_path / "r").exists()


def test_cli_defaults_are_the_training_defaults():
    """The `cavr` parser (built without importing JAX) states the training defaults."""
    from eval.cli.main import build_parser

    parser = build_parser()
    train = parser.parse_args(["train-encoder", "--out", "x"])
    assert (train.epochs, train.batch_size) == (train_encoder.DEFAULT_EPOCHS,
                                                train_encoder.DEFAULT_BATCH)
    assert train.handler == "train.train_encoder:run"
    bench = parser.parse_args(["bench", "encoder"])
    assert bench.batch == train_encoder.DEFAULT_BATCH == bench_encoder.DEFAULT_BATCH
    assert bench.handler == "train.bench_encoder:run"


def test_bench_runs_at_tiny_size(tmp_path, capsys):
    from eval.cli.main import main

    path = tmp_path / "bench.json"
    args = ["--tiny", "--batch", "2", "--embed-batch", "4", "--reps", "1", "--json", str(path)]
    assert main(["bench", "encoder", *args]) == 0
    record = json.loads(path.read_text())
    assert record["train_pairs_per_s"] > 0 and record["embed_clouds_per_s"] > 0
    assert record["batch"] == 2 and record["device"].startswith("cpu")
    assert "pairs/s" in capsys.readouterr().out
    assert record["host_loop_pairs_per_s"] > 0 and record["device_scan_pairs_per_s"] > 0


def test_epoch_chunks_cover_the_shuffle_once():
    order = np.random.default_rng(3).permutation(50)
    chunks = train_encoder.epoch_chunks(order, batch_size=4, steps_per_epoch=12, chunk=5)
    assert [idx.shape for idx, _ in chunks] == [(5, 4)] * 3
    live = np.concatenate([lv for _, lv in chunks])
    assert live.tolist() == [True] * 12 + [False] * 3
    rows = np.concatenate([idx for idx, _ in chunks])[live]
    np.testing.assert_array_equal(rows, np.sort(order[:48].reshape(12, 4), axis=1))


def test_scanned_steps_equal_the_step_loop():
    """make_train_steps (pairs on the device, padded chunks) takes exactly the steps of
    make_train_step fed batch by batch, and a skipped step changes nothing."""
    import jax
    import jax.numpy as jnp

    from cavr_jax.pointnet2 import init_encoder

    rng = np.random.default_rng(0)
    n, batch = 24, 4
    pts = lambda: (0.1 * rng.normal(size=(n, TINY.num_points, 3))).astype(np.float32)
    val = lambda: rng.uniform(size=(n, TINY.num_points)) > 0.2
    data = (pts(), val(), pts(), val(), (np.arange(n) % 2).astype(np.int32))
    opt = train_encoder.make_optimizer()
    chunks = train_encoder.epoch_chunks(rng.permutation(n), batch, steps_per_epoch=5, chunk=3)
    params = init_encoder(TINY, 0)
    state = (params, opt.init(params))
    step = train_encoder.make_train_step(TINY, opt)
    looped = jax.tree.map(jnp.copy, state)
    want = []
    for idx, live in chunks:
        for row in idx[live]:
            *looped, loss = step(*looped, tuple(jnp.asarray(a[row]) for a in data))
            want.append(float(loss))
    steps = train_encoder.make_train_steps(TINY, opt)
    scanned, got = jax.tree.map(jnp.copy, state), []
    for idx, live in chunks:
        *scanned, loss = steps(*scanned, jax.device_put(data), idx, live)
        got.extend(np.asarray(loss)[live].tolist())
    np.testing.assert_allclose(got, want, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(scanned), jax.tree.leaves(looped)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    none = np.zeros(3, bool)
    *same, _ = steps(*jax.tree.map(jnp.copy, state), jax.device_put(data), chunks[0][0], none)
    for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
