"""Contrastive training of the PointNet++ geometric encoder on partial-view pairs.

    cavr train-encoder --out DIR [--pairs N] [--epochs E] [--seed S] [--batch-size B]

Loss, on the cosine similarity ``s`` of the two unit embeddings of a pair:
``(1 - s)^2`` for a positive pair, ``max(0, s - margin)^2`` for a negative one (mean over
the batch). Adam (lr 1e-3, b1 0.9, b2 0.999, eps 1e-8); one step per batch of ``batch_size``
pairs (the remainder of an epoch's shuffle is dropped: fixed shapes). The training pairs are
sent to the device once, and each device call is a ``lax.scan`` of ``STEPS_PER_CALL`` steps
that gathers its batches there (``make_train_steps``): no per-step transfer or dispatch, the
same steps as ``make_train_step`` fed one batch at a time (tests). The test pairs are
evaluated every ``eval_every`` epochs and after the last one.

The run folder::

    config.json        the run's configuration (network, views, optimiser, loss)
    pairs.npz          the generated pairs (cache: a resumed run does not regenerate)
    encoder/           cavr_jax.encoder_io checkpoint of the latest epoch, with its metrics
    state/             resume state (parameters, Adam state, epoch, history; no pickle)
    metrics.json       final metrics; everything but "timing" is reproducible
    curves.png         loss and test metrics per epoch

Same seed on the same device gives the same metrics: the initial parameters come from the
seed, epoch e shuffles with ``default_rng([seed, e])``, and the pairs are seeded.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from cavr_jax.encoder_io import ENCODER_SUBDIR, save_encoder
from cavr_jax.pointnet2 import EncoderConfig, PointNet2Encoder, encode_batch, init_encoder
from eval.errors import UsageError
from train.metrics import accuracy_at, best_threshold, roc_auc
from train.pairs import PairSplit, ViewConfig, level_views, load_or_make_pairs, split_sizes
from train.run_files import (
    HISTORY_KEYS,
    RunError,
    load_state,
    plot_curves,
    save_state,
    write_json,
)

ADAM = {"learning_rate": 1e-3, "b1": 0.9, "b2": 0.999, "eps": 1e-8}
MARGIN = 0.3
DEFAULT_EPOCHS = 100
DEFAULT_BATCH = 64
EVAL_BATCH = 256
STEPS_PER_CALL = 100  # training steps a device call scans (progress between calls)
DEFAULT_CONFIG = EncoderConfig()


def pair_loss(params, config: EncoderConfig, batch, margin: float):
    """Mean contrastive loss of a batch.

    Args:
      params: encoder parameters.
      config: the network's config (static).
      batch: (points_a (B, N, 3), valid_a (B, N), points_b, valid_b, label (B,)).
      margin: negatives are pushed below this cosine similarity.

    Returns:
      scalar loss.
    """
    pa, va, pb, vb, label = batch
    apply = jax.vmap(lambda p, v: PointNet2Encoder(config).apply({"params": params}, p, v))
    emb = apply(jnp.concatenate([pa, pb]), jnp.concatenate([va, vb]))
    ea, eb = jnp.split(emb, 2)
    return contrastive_loss(ea, eb, label, margin)


def contrastive_loss(ea, eb, label, margin: float):
    """Mean of ``(1 - s)^2`` over positive pairs and ``max(0, s - margin)^2`` over negative
    ones, ``s`` the cosine similarity of unit embeddings ``ea``, ``eb`` (B, D)."""
    sim = jnp.sum(ea * eb, axis=-1)
    y = label.astype(jnp.float32)
    loss = y * (1.0 - sim) ** 2 + (1.0 - y) * jnp.maximum(sim - margin, 0.0) ** 2
    return jnp.mean(loss)


def make_optimizer() -> optax.GradientTransformation:
    """Adam with the paper's settings."""
    return optax.adam(**ADAM)


def _update(params, opt_state, batch, config: EncoderConfig, optimizer, margin: float):
    """One Adam step on ``batch``: (params, opt_state, loss)."""
    loss, grads = jax.value_and_grad(pair_loss)(params, config, batch, margin)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


def make_train_step(config: EncoderConfig, optimizer, margin: float = MARGIN):
    """A jit-compiled ``step(params, opt_state, batch) -> (params, opt_state, loss)``."""

    def step(params, opt_state, batch):
        return _update(params, opt_state, batch, config, optimizer, margin)

    return jax.jit(step, donate_argnums=(0, 1))


def make_train_steps(config: EncoderConfig, optimizer, margin: float = MARGIN):
    """A jit-compiled ``steps(params, opt_state, data, order, live) -> (params, opt_state,
    losses)``: a ``lax.scan`` of training steps on pairs held on the device.

    ``data`` is the device-resident tuple (points_a (P, N, 3), valid_a (P, N), points_b,
    valid_b, label (P,)) of the training pairs; row ``k`` of ``order`` (K, B) int32 holds the
    pair indices of step ``k``, which runs only where ``live[k]`` (a padded step is skipped,
    so chunks of one length cover an epoch of any length and compile once). Each step is
    ``make_train_step``'s, on ``data``'s rows ``order[k]``.
    """

    def steps(params, opt_state, data, order, live):
        def body(carry, row):
            idx, run = row
            batch = jax.tree.map(lambda a: jnp.take(a, idx, axis=0), data)
            update = lambda c: _update(*c, batch, config, optimizer, margin)
            skip = lambda c: (*c, jnp.float32(0.0))
            params, opt_state, loss = lax.cond(run, update, skip, carry)
            return (params, opt_state), loss

        (params, opt_state), losses = lax.scan(body, (params, opt_state), (order, live))
        return params, opt_state, losses

    return jax.jit(steps, donate_argnums=(0, 1))


def epoch_chunks(order: np.ndarray, batch_size: int, steps_per_epoch: int,
                 chunk: int = STEPS_PER_CALL) -> list[tuple[np.ndarray, np.ndarray]]:
    """An epoch's shuffle cut into ``make_train_steps`` calls of ``chunk`` steps each:
    [(order (chunk, B) int32, live (chunk,) bool)], each step's indices sorted (as the
    pairs are stored), the last chunk padded with skipped steps."""
    idx = np.sort(order[: steps_per_epoch * batch_size].reshape(steps_per_epoch, batch_size),
                  axis=1).astype(np.int32)
    chunk = max(1, min(chunk, steps_per_epoch))
    n_calls = -(-steps_per_epoch // chunk)
    pad = n_calls * chunk - steps_per_epoch
    idx = np.concatenate([idx, np.zeros((pad, batch_size), np.int32)])
    live = np.arange(n_calls * chunk) < steps_per_epoch
    return [(idx[i * chunk:(i + 1) * chunk], live[i * chunk:(i + 1) * chunk])
            for i in range(n_calls)]


def pair_similarity(params, config: EncoderConfig, split: PairSplit, batch: int = EVAL_BATCH,
                    limit: int | None = None) -> np.ndarray:
    """Cosine similarity (P,) of the embeddings of each pair, in fixed-size chunks."""
    n = len(split) if limit is None else min(limit, len(split))
    batch = max(1, min(batch, n))
    sims = np.zeros((n,), np.float64)
    for start in range(0, n, batch):
        idx = np.minimum(np.arange(start, start + batch), n - 1)  # pad the last chunk
        pts = np.concatenate([split.points_a[idx], split.points_b[idx]])
        val = np.concatenate([split.valid_a[idx], split.valid_b[idx]])
        emb = np.asarray(encode_batch(params, config, jnp.asarray(pts), jnp.asarray(val)))
        stop = min(start + batch, n)
        sims[start:stop] = np.sum(emb[:batch] * emb[batch:], axis=-1)[: stop - start]
    return sims


def evaluate(params, config: EncoderConfig, split: PairSplit, limit: int | None = None) -> dict:
    """Metrics on (the first ``limit``) pairs of ``split``.

    Returns:
      dict: auc, accuracy (at the best threshold), threshold, auc_same_family and
      auc_other_family (positives against only the same-family or only the other-family
      negatives), pairs, similarity (P,).
    """
    sims = pair_similarity(params, config, split, limit=limit)
    labels = split.label[: sims.size]
    fam = split.pool.family
    same_family = fam[split.inst_a[: sims.size]] == fam[split.inst_b[: sims.size]]
    acc, thr = best_threshold(sims, labels)
    sub = lambda keep: roc_auc(sims[keep], labels[keep])
    return {"auc": roc_auc(sims, labels), "accuracy": acc, "threshold": thr,
            "auc_same_family": sub((labels == 1) | same_family),
            "auc_other_family": sub((labels == 1) | ~same_family),
            "pairs": int(sims.size), "similarity": sims}


def _run_config(pairs, epochs, seed, batch_size, config, views, margin, eval_every) -> dict:
    n_train, n_test = split_sizes(pairs)
    return {
        "encoder": config.to_dict(), "views": dataclasses.asdict(views),
        "pairs": pairs, "train_pairs": n_train, "test_pairs": n_test, "epochs": epochs,
        "seed": seed, "batch_size": batch_size, "optimizer": {"name": "adam", **ADAM},
        "loss": {"name": "cosine_contrastive", "margin": margin}, "eval_every": eval_every,
    }


def _check_resumable(out_dir: Path, run_config: dict) -> None:
    """Raises one sentence when ``out_dir`` holds a run of another configuration."""
    path = out_dir / "config.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        raise RunError(f"{path} is not readable JSON; use a new --out folder.") from None
    new = json.loads(json.dumps(run_config))  # tuples as lists, as read back
    diff = sorted(k for k in set(old) | set(new) if k != "epochs" and old.get(k) != new.get(k))
    if diff:
        raise RunError(f"{out_dir} holds a run with a different {diff[0]!r}; "
                       "use a new --out folder or the same settings.")


def _json_float(x: float):
    return None if x is None or not math.isfinite(x) else float(x)


def train_and_evaluate(out_dir, pairs: int = 77000, epochs: int = DEFAULT_EPOCHS,
                       seed: int = 0, batch_size: int = DEFAULT_BATCH,
                       config: EncoderConfig = DEFAULT_CONFIG, progress: bool = True, *,
                       views: ViewConfig | None = None, margin: float = MARGIN,
                       eval_every: int = 1, max_epochs_this_call: int | None = None,
                       level: str = "standard") -> dict:
    """Trains (or resumes) the run in ``out_dir`` and returns its metrics.

    Args:
      out_dir: run folder (created; an existing run of the same configuration resumes, and
        may be extended to more epochs).
      pairs: pairs in all (train + test, split 10:1).
      epochs: epochs to reach in total.
      seed: seeds the pairs, the initial parameters and the shuffles.
      batch_size: pairs per step.
      config: the network.
      progress: show tqdm progress bars.
      views: how views are rendered (default: the views of ``level``,
        ``train.pairs.level_views``).
      margin: negative margin of the loss.
      eval_every: evaluate the test pairs every this many epochs (and after the last).
      max_epochs_this_call: stop after this many epochs in this call (time-sliced jobs);
        call again to go on.
      level: the generator level whose views and negatives the pairs follow ("standard" or
        "hard": occluded views, three negatives in four look-alikes).

    Returns:
      the metrics dict written to ``metrics.json`` ("complete" tells whether ``epochs`` was
      reached).
    """
    out_dir = Path(out_dir)
    views = views or level_views(level, config.num_points)
    if views.num_points != config.num_points:
        raise RunError(f"views.num_points {views.num_points} must equal the encoder's "
                       f"num_points {config.num_points}.")
    run_config = _run_config(pairs, epochs, seed, batch_size, config, views, margin, eval_every)
    if batch_size > run_config["train_pairs"]:
        raise RunError(f"batch_size {batch_size} exceeds the {run_config['train_pairs']} "
                       "training pairs.")
    out_dir.mkdir(parents=True, exist_ok=True)
    _check_resumable(out_dir, run_config)
    write_json(out_dir / "config.json", run_config)

    t0 = time.perf_counter()
    data = load_or_make_pairs(out_dir / "pairs.npz", pairs, seed, views, progress=progress)
    data_seconds = time.perf_counter() - t0
    train, test = data["train"], data["test"]

    optimizer = make_optimizer()
    params = init_encoder(config, seed)
    opt_state = optimizer.init(params)
    history = {k: [] for k in HISTORY_KEYS}
    start_epoch = 0
    restored = load_state(out_dir, params, opt_state)
    if restored is not None:
        params, opt_state, start_epoch, history = restored
        params, opt_state = jax.tree.map(jnp.asarray, (params, opt_state))
    steps = make_train_steps(config, optimizer, margin)
    steps_per_epoch = len(train) // batch_size
    stop_epoch = epochs if max_epochs_this_call is None else min(
        epochs, start_epoch + max_epochs_this_call)
    # The training pairs stay on the device; each call scans STEPS_PER_CALL steps.
    data = jax.device_put((train.points_a, train.valid_a, train.points_b, train.valid_b,
                           train.label))

    bar = None
    if progress and stop_epoch > start_epoch:
        from tqdm import tqdm

        bar = tqdm(total=(stop_epoch - start_epoch) * steps_per_epoch, desc="training",
                   unit="step", initial=0)
    last_eval = None
    for epoch in range(start_epoch, stop_epoch):
        order = np.random.default_rng([seed, epoch]).permutation(len(train))
        losses = []
        t_epoch = time.perf_counter()
        for idx, live in epoch_chunks(order, batch_size, steps_per_epoch):
            params, opt_state, loss = steps(params, opt_state, data, idx, live)
            loss = np.asarray(loss)[live]  # waits for the call: the bar shows real progress
            losses.append(loss)
            if bar is not None:
                bar.update(int(live.sum()))
                bar.set_postfix(epoch=epoch + 1, loss=f"{float(loss[-1]):.4f}")
        mean_loss = float(np.mean(np.concatenate(losses)))
        history["train_seconds"].append(time.perf_counter() - t_epoch)
        history["loss"].append(mean_loss)
        if (epoch + 1) % eval_every == 0 or epoch + 1 == epochs:
            last_eval = evaluate(params, config, test)
            scores = (last_eval["auc"], last_eval["accuracy"], last_eval["threshold"])
        else:
            scores = (math.nan,) * 3
        for key, value in zip(("test_auc", "test_accuracy", "test_threshold"), scores):
            history[key].append(value)
        if bar is not None:
            bar.set_postfix(epoch=epoch + 1, loss=f"{mean_loss:.4f}",
                            auc=f"{scores[0]:.3f}")
        epoch_metrics = {"epoch": epoch + 1, "loss": mean_loss,
                         "test_auc": _json_float(scores[0]),
                         "test_accuracy": _json_float(scores[1])}
        save_encoder(out_dir / ENCODER_SUBDIR, params, config, metrics=epoch_metrics,
                     step=(epoch + 1) * steps_per_epoch)
        save_state(out_dir, params, opt_state, epoch + 1, history)
    if bar is not None:
        bar.close()

    done = len(history["loss"])
    if last_eval is None and done > 0:
        last_eval = evaluate(params, config, test)
    metrics = _final_metrics(params, config, train, test, history, last_eval, run_config,
                             data_seconds, complete=done >= epochs)
    if done > 0:
        save_encoder(out_dir / ENCODER_SUBDIR, params, config, metrics=metrics,
                     step=done * steps_per_epoch)
    write_json(out_dir / "metrics.json", metrics)
    if done > 0:
        plot_curves(out_dir / "curves.png", history,
                    f"encoder, {run_config['train_pairs']} train pairs, seed {seed}")
    return metrics


def _final_metrics(params, config, train, test, history, last_eval, run_config,
                   data_seconds, complete) -> dict:
    """The metrics dict of a run: reproducible fields plus a "timing" section."""
    done = len(history["loss"])
    trained = done * (len(train) // run_config["batch_size"]) * run_config["batch_size"]
    seconds = float(np.sum(history["train_seconds"]))
    metrics = {
        "complete": bool(complete), "epochs_done": done, "epochs": run_config["epochs"],
        "train_pairs": len(train), "test_pairs": len(test), "seed": run_config["seed"],
        "loss_per_epoch": history["loss"],
        "test_auc_per_epoch": [_json_float(x) for x in history["test_auc"]],
        "test_accuracy_per_epoch": [_json_float(x) for x in history["test_accuracy"]],
        "timing": {"train_seconds": seconds, "data_seconds": data_seconds,
                   "pairs_per_s": trained / seconds if seconds > 0 else None,
                   "device": jax.devices()[0].device_kind},
    }
    if last_eval is not None:
        # The best threshold on the test pairs is optimistic; also report the accuracy at the
        # threshold chosen on (up to as many) training pairs.
        held = evaluate(params, config, train, limit=len(test))
        metrics.update({
            "test_auc": last_eval["auc"], "test_accuracy": last_eval["accuracy"],
            "test_threshold": last_eval["threshold"],
            "test_auc_same_family_negatives": last_eval["auc_same_family"],
            "test_auc_other_family_negatives": last_eval["auc_other_family"],
            "train_threshold": held["threshold"],
            "test_accuracy_at_train_threshold": accuracy_at(
                last_eval["similarity"], test.label, held["threshold"]),
            "train_subset_auc": held["auc"],
        })
    return metrics


def run(args) -> int:
    """``cavr train-encoder`` from parsed arguments (``eval.cli.main``): trains (or resumes)
    the run and prints its test figures; UsageError / RunError for a bad value or folder."""
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder.")
    config = EncoderConfig()
    if args.encoder_config is not None:
        try:
            config = EncoderConfig.from_dict(json.loads(Path(args.encoder_config).read_text()))
        except (OSError, ValueError, TypeError) as err:
            raise UsageError(f"--encoder-config {args.encoder_config} is not a readable "
                             f"EncoderConfig JSON ({type(err).__name__}).") from None
    metrics = train_and_evaluate(out, args.pairs, args.epochs, args.seed, args.batch_size,
                                 config, progress=not args.quiet, level=args.level)
    print(f"test pairs {metrics['test_pairs']}: accuracy {metrics.get('test_accuracy', 0):.4f}"
          f" (best threshold), ROC AUC {metrics.get('test_auc', 0):.4f}; wrote {out}")
    return 0
