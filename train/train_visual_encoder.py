"""Contrastive training of the learned visual extractor (``cavr_jax.visual_encoder``).

    cavr train-visual-encoder --out DIR [--pairs N] [--epochs E] [--seed S]
        [--batch-size B] [--resolution R] [--quiet]      (or python -m train.train_visual_encoder)

The pairs are rendered RGB views of library instances (``train.visual_pairs``: three
negatives in four are look-alikes, same family and look). An object's embedding is the masked
mean of the CNN's per-pixel features over its pixels, L2-normalised; on the cosine
similarity ``s`` of a pair's two embeddings the loss is ``(1 - s)^2`` for a positive pair and
``max(0, s - margin)^2`` for a negative one (mean over the batch), as ``train.train_encoder``.
Adam (lr 1e-3, b1 0.9, b2 0.999, eps 1e-8); one jit-compiled step per batch of
``batch_size`` pairs (the remainder of an epoch's shuffle is dropped); each training view is
mirrored left-right with probability 1/2 (``default_rng([seed, epoch, 1])``).

``evaluate_hsv`` scores the fixed HSV histogram (``features.hsv_histogram``, the same masked
mean and cosine) on the same pairs with the same metrics, so both can be reported side by
side; ``metrics.json`` holds both.

The run folder::

    config.json    the run's configuration (network, views, optimiser, loss)
    pairs.npz      the rendered pairs (cache: a rerun with the same settings reuses it)
    encoder/       cavr_jax.visual_encoder checkpoint of the latest epoch, with its metrics
    metrics.json   final metrics (test ROC AUC overall, against look-alike negatives only and
                   against the other negatives only, accuracy at the best threshold, the
                   HSV baseline's same figures); everything but "timing" is reproducible

A rerun trains from the start (there is no resume state). Same seed on the same device
gives the same metrics: the initial weights, the shuffles, the flips and the pairs are seeded.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cavr_jax import features
from cavr_jax.visual_encoder import (
    ENCODER_SUBDIR,
    VisualEncoderCheckpointError,
    VisualEncoderConfig,
    VisualParams,
    embed_masked,
    encode_frames,
    init_visual_encoder,
    save_visual_encoder,
)
from eval.cli.args import Parser, UsageError
from train.metrics import accuracy_at, best_threshold, roc_auc
from train.pairs import split_sizes
from train.run_files import RunError, write_json
from train.train_encoder import ADAM, MARGIN, contrastive_loss
from train.visual_pairs import (
    DEFAULT_VIEWS,
    VisualPairSplit,
    VisualViewConfig,
    load_or_make_pairs,
)

DEFAULT_PAIRS = 8800  # 8,000 train + 800 test
DEFAULT_EPOCHS = 5
DEFAULT_BATCH = 64
EVAL_BATCH = 256
LOSS_PROBE = 512  # training pairs the initial and final loss are measured on
DEFAULT_CONFIG = VisualEncoderConfig()


def pair_loss(params: VisualParams, batch, margin: float):
    """Mean contrastive loss of a batch.

    Args:
      params: VisualParams (config static).
      batch: (rgb_a (B, H, W, 3) uint8, mask_a (B, H, W), rgb_b, mask_b, label (B,)).
      margin: negatives are pushed below this cosine similarity.

    Returns:
      scalar loss.
    """
    ra, ma, rb, mb, label = batch
    emb = embed_masked(encode_frames(params, jnp.concatenate([ra, rb])),
                       jnp.concatenate([ma, mb]))
    ea, eb = jnp.split(emb, 2)
    return contrastive_loss(ea, eb, label, margin)


def make_optimizer(learning_rate: float = ADAM["learning_rate"]) -> optax.GradientTransformation:
    """Adam with ``ADAM``'s settings (and ``learning_rate``)."""
    return optax.adam(**{**ADAM, "learning_rate": learning_rate})


def make_train_step(optimizer, margin: float = MARGIN):
    """A jit-compiled ``step(params, opt_state, batch) -> (params, opt_state, loss)``."""

    def step(params, opt_state, batch):
        loss, grads = jax.value_and_grad(pair_loss)(params, batch, margin)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return jax.jit(step, donate_argnums=(0, 1))


@jax.jit
def _embed_learned(params: VisualParams, rgb, mask):
    return embed_masked(encode_frames(params, rgb), mask)


@jax.jit
def _batch_loss(params: VisualParams, batch):
    return pair_loss(params, batch, MARGIN)


def _embed_hsv_fn(cfg: features.FeatureConfig):
    return jax.jit(lambda rgb, mask: embed_masked(features.batch_pixel_features(rgb, cfg), mask))


def _similarity(embed, split: VisualPairSplit, batch: int, limit: int | None) -> np.ndarray:
    """Cosine similarity (P,) of each pair's embeddings, ``embed(rgb, mask)`` in fixed chunks."""
    n = len(split) if limit is None else min(limit, len(split))
    batch = max(1, min(batch, n))
    sims = np.zeros((n,), np.float64)
    for start in range(0, n, batch):
        idx = np.minimum(np.arange(start, start + batch), n - 1)  # pad the last chunk
        rgb = np.concatenate([split.rgb_a[idx], split.rgb_b[idx]])
        mask = np.concatenate([split.mask_a[idx], split.mask_b[idx]])
        emb = np.asarray(embed(jnp.asarray(rgb), jnp.asarray(mask)))
        stop = min(start + batch, n)
        sims[start:stop] = np.sum(emb[:batch] * emb[batch:], axis=-1)[: stop - start]
    return sims


def score_pairs(sims: np.ndarray, split: VisualPairSplit) -> dict:
    """The pair metrics of similarities ``sims`` of (the first ``len(sims)``) pairs.

    Returns:
      dict: auc, accuracy (at the best threshold), threshold, auc_lookalike and auc_other
      (positives against only the look-alike or only the other negatives), pairs, similarity.
    """
    n = sims.size
    labels = split.label[:n]
    alike = split.lookalike[:n]
    acc, thr = best_threshold(sims, labels)
    sub = lambda keep: roc_auc(sims[keep], labels[keep])
    return {"auc": roc_auc(sims, labels), "accuracy": acc, "threshold": thr,
            "auc_lookalike": sub((labels == 1) | alike),
            "auc_other": sub((labels == 1) | ((labels == 0) & ~alike)),
            "pairs": int(n), "similarity": sims}


def evaluate(params: VisualParams, split: VisualPairSplit, limit: int | None = None,
             batch: int = EVAL_BATCH) -> dict:
    """The learned extractor's metrics (``score_pairs``) on (the first ``limit``) pairs."""
    embed = lambda rgb, mask: _embed_learned(params, rgb, mask)
    return score_pairs(_similarity(embed, split, batch, limit), split)


def evaluate_hsv(split: VisualPairSplit, cfg: features.FeatureConfig = features.DEFAULT_FEATURES,
                 limit: int | None = None, batch: int = EVAL_BATCH) -> dict:
    """The HSV histogram's metrics (``score_pairs``) on the same pairs: the masked mean of
    ``features.hsv_histogram`` over the object's pixels, L2-normalised, cosine similarity."""
    return score_pairs(_similarity(_embed_hsv_fn(cfg), split, batch, limit), split)


def mean_loss(params: VisualParams, split: VisualPairSplit, limit: int = LOSS_PROBE,
              batch: int = DEFAULT_BATCH) -> float:
    """Mean loss over the first ``limit`` pairs of ``split`` (whole batches, unflipped)."""
    n = min(limit, len(split))
    batch = max(1, min(batch, n))
    losses = []
    for start in range(0, n - batch + 1, batch):
        sl = slice(start, start + batch)
        losses.append(float(_batch_loss(params, _batch(split, np.arange(n)[sl]))))
    return float(np.mean(losses))


def _batch(split: VisualPairSplit, idx, flip=None):
    ra, ma, rb, mb = split.rgb_a[idx], split.mask_a[idx], split.rgb_b[idx], split.mask_b[idx]
    if flip is not None:  # (2, B) bool: mirror side a / side b left-right
        fa, fb = flip[0][:, None, None], flip[1][:, None, None]
        ra = np.where(fa[..., None], ra[:, :, ::-1], ra)
        ma = np.where(fa, ma[:, :, ::-1], ma)
        rb = np.where(fb[..., None], rb[:, :, ::-1], rb)
        mb = np.where(fb, mb[:, :, ::-1], mb)
    return tuple(jnp.asarray(x) for x in (ra, ma, rb, mb, split.label[idx]))


def _json_float(x):
    return None if x is None or not math.isfinite(x) else float(x)


def _public(ev: dict) -> dict:
    """The JSON figures of a ``score_pairs`` dict."""
    return {"auc": ev["auc"], "auc_lookalike_negatives": _json_float(ev["auc_lookalike"]),
            "auc_other_negatives": _json_float(ev["auc_other"]), "accuracy": ev["accuracy"],
            "threshold": ev["threshold"], "pairs": ev["pairs"]}


def train_and_evaluate(out_dir, pairs: int = DEFAULT_PAIRS, epochs: int = DEFAULT_EPOCHS,
                       seed: int = 0, batch_size: int = DEFAULT_BATCH,
                       config: VisualEncoderConfig = DEFAULT_CONFIG, progress: bool = True, *,
                       views: VisualViewConfig = DEFAULT_VIEWS, margin: float = MARGIN,
                       eval_every: int = 1, flip: bool = True,
                       learning_rate: float = ADAM["learning_rate"]) -> dict:
    """Trains the CNN in ``out_dir`` from scratch and returns its metrics.

    Args:
      out_dir: run folder (created; an earlier run there is replaced, its pairs cache reused
        when the settings match).
      pairs: pairs in all (train + test, split 10:1).
      epochs: epochs to train.
      seed: seeds the pairs, the initial weights, the shuffles and the flips.
      batch_size: pairs per step.
      config: the network.
      progress: show tqdm progress bars.
      views: how views are rendered and paired.
      margin: negative margin of the loss.
      eval_every: evaluate the test pairs every this many epochs (and after the last).
      flip: mirror training views left-right at random.
      learning_rate: Adam's step size.

    Returns:
      the metrics dict written to ``metrics.json``.

    Raises:
      RunError: one sentence, for a bad value or a diverged run.
    """
    out_dir = Path(out_dir)
    for name, value, low in (("pairs", pairs, 22), ("epochs", epochs, 1),
                             ("batch_size", batch_size, 1), ("eval_every", eval_every, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise RunError(f"{name} must be an integer of at least {low}, got {value!r}.")
    n_train, n_test = split_sizes(pairs)
    if batch_size > n_train:
        raise RunError(f"batch_size {batch_size} exceeds the {n_train} training pairs.")
    run_config = {
        "encoder": config.to_dict(), "views": dataclasses.asdict(views), "pairs": pairs,
        "train_pairs": n_train, "test_pairs": n_test, "epochs": epochs, "seed": seed,
        "batch_size": batch_size,
        "optimizer": {"name": "adam", **ADAM, "learning_rate": learning_rate},
        "loss": {"name": "cosine_contrastive", "margin": margin,
                 "embedding": "masked mean of per-pixel features, L2-normalised"},
        "augment": {"flip_left_right": flip}, "eval_every": eval_every,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "config.json", run_config)

    t0 = time.perf_counter()
    data = load_or_make_pairs(out_dir / "pairs.npz", pairs, seed, views, progress=progress)
    data_seconds = time.perf_counter() - t0
    train, test = data["train"], data["test"]

    optimizer = make_optimizer(learning_rate)
    params = init_visual_encoder(config, seed)
    initial_loss = mean_loss(params, train, batch=batch_size)
    opt_state = optimizer.init(params)
    step = make_train_step(optimizer, margin)
    steps_per_epoch = len(train) // batch_size
    history = {"loss": [], "test_auc": [], "train_seconds": []}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=epochs * steps_per_epoch, desc="training", unit="step")
    last_eval = None
    for epoch in range(epochs):
        order = np.random.default_rng([seed, epoch]).permutation(len(train))
        flips = np.random.default_rng([seed, epoch, 1]).random((2, len(train))) < 0.5
        losses = []
        t_epoch = time.perf_counter()
        for i in range(steps_per_epoch):
            idx = np.sort(order[i * batch_size:(i + 1) * batch_size])
            batch = _batch(train, idx, flips[:, idx] if flip else None)
            params, opt_state, loss = step(params, opt_state, batch)
            losses.append(loss)
            if bar is not None:
                bar.update(1)
                if i % 20 == 0:
                    bar.set_postfix(epoch=epoch + 1, loss=f"{float(loss):.4f}")
        history["loss"].append(float(np.mean(np.asarray(jax.device_get(losses)))))
        if not math.isfinite(history["loss"][-1]):
            raise RunError(f"Training diverged in epoch {epoch + 1} (the loss is not finite); "
                           "use a lower learning rate.")
        history["train_seconds"].append(time.perf_counter() - t_epoch)
        if (epoch + 1) % eval_every == 0 or epoch + 1 == epochs:
            last_eval = evaluate(params, test)
            history["test_auc"].append(last_eval["auc"])
        else:
            history["test_auc"].append(math.nan)
        if bar is not None:
            bar.set_postfix(epoch=epoch + 1, loss=f"{history['loss'][-1]:.4f}",
                            auc=f"{history['test_auc'][-1]:.3f}")
        save_visual_encoder(out_dir / ENCODER_SUBDIR, params, config,
                            metrics={"epoch": epoch + 1, "loss": history["loss"][-1],
                                     "test_auc": _json_float(history["test_auc"][-1])},
                            step=(epoch + 1) * steps_per_epoch)
    if bar is not None:
        bar.close()

    held = evaluate(params, train, limit=len(test))  # threshold chosen on training pairs
    hsv = evaluate_hsv(test)
    seconds = float(np.sum(history["train_seconds"]))
    metrics = {
        "complete": True, "epochs": epochs, "train_pairs": len(train), "test_pairs": len(test),
        "seed": seed, "loss_per_epoch": history["loss"],
        "test_auc_per_epoch": [_json_float(x) for x in history["test_auc"]],
        "initial_train_loss": initial_loss, "final_train_loss": mean_loss(
            params, train, batch=batch_size),
        "test_auc": last_eval["auc"],
        "test_auc_lookalike_negatives": _json_float(last_eval["auc_lookalike"]),
        "test_auc_other_negatives": _json_float(last_eval["auc_other"]),
        "test_accuracy": last_eval["accuracy"], "test_threshold": last_eval["threshold"],
        "train_threshold": held["threshold"],
        "test_accuracy_at_train_threshold": accuracy_at(
            last_eval["similarity"], test.label, held["threshold"]),
        "test_lookalike_negatives": int(np.sum(test.lookalike)),
        "test_other_negatives": int(np.sum((test.label == 0) & ~test.lookalike)),
        "hsv_baseline": _public(hsv),
        "timing": {"train_seconds": seconds, "data_seconds": data_seconds,
                   "pairs_per_s": steps_per_epoch * batch_size * epochs / seconds
                   if seconds > 0 else None,
                   "device": jax.devices()[0].device_kind},
    }
    save_visual_encoder(out_dir / ENCODER_SUBDIR, params, config, metrics=metrics,
                        step=epochs * steps_per_epoch)
    write_json(out_dir / "metrics.json", metrics)
    return metrics


def _print_metrics(metrics: dict, out) -> None:
    hsv = metrics["hsv_baseline"]
    print(f"test pairs {metrics['test_pairs']}:          AUC   look-alike  other   accuracy")
    print(f"  learned_cnn                {metrics['test_auc']:.4f}  "
          f"{metrics['test_auc_lookalike_negatives']:.4f}      "
          f"{metrics['test_auc_other_negatives']:.4f}  {metrics['test_accuracy']:.4f}")
    print(f"  hsv_hist                   {hsv['auc']:.4f}  {hsv['auc_lookalike_negatives']:.4f}"
          f"      {hsv['auc_other_negatives']:.4f}  {hsv['accuracy']:.4f}")
    print(f"wrote {out}")


def run(args) -> int:
    """``cavr train-visual-encoder`` from parsed arguments (``eval.cli.main``): trains the run
    and prints its test figures beside the HSV feature's; UsageError / RunError for a bad
    value or folder."""
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder.")
    n_train = split_sizes(args.pairs)[0]
    if args.batch_size > n_train:
        raise UsageError(f"--batch-size {args.batch_size} exceeds the {n_train} training "
                         f"pairs of --pairs {args.pairs}.")
    views = dataclasses.replace(DEFAULT_VIEWS, resolution=args.resolution)
    metrics = train_and_evaluate(out, args.pairs, args.epochs, args.seed, args.batch_size,
                                 progress=not args.quiet, views=views)
    _print_metrics(metrics, out)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Returns 0 on success, 2 with one sentence on stderr for a bad value or folder."""
    parser = Parser(prog="python -m train.train_visual_encoder",
                    description=__doc__.splitlines()[0])
    from eval.cli.main import visual_encoder_args

    visual_encoder_args(parser)
    try:
        return run(parser.parse_args(argv))
    except (UsageError, RunError, VisualEncoderCheckpointError) as err:
        print(f"train_visual_encoder: {err}", file=sys.stderr)
        return 2
    except SystemExit as done:  # --help
        return int(done.code or 0)


if __name__ == "__main__":
    sys.exit(main())
