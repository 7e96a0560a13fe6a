"""Training of the semantic search prior (``cavr_jax.semantic``): ``cavr train-semantic``.

    cavr train-semantic --out DIR [--dataset roomr] [--level standard] [--episodes 96]
        [--preset quick] [--snapshots 8] [--epochs 30] [--seed 0] [--quiet]

Data: the coverage walkthrough (CAVR's exploration ablation, seeded random unseen cells) runs
on the first ``--episodes`` rooms of the generator's *train* split; at ``--snapshots`` evenly
spaced steps the agent's maps are pooled to lattice blocks (``semantic.block_inputs``). The
target of a block is 1 where one of the room's objects lies in it (its centre in the goal
state, which the walkthrough shows), else 0; only the blocks inside the room (its floor-plan
rectangles) count, in the loss and in the metrics. One room in eight is held out as the test set
(whole rooms, never split across the sets).

Loss: binary cross-entropy a block, positives weighted by the negatives-to-positives ratio of
the training set (objects fill about 1% of the blocks). Adam (lr 1e-3), mini-batches of 16
maps, ``--epochs`` epochs.

Metrics (``metrics.json``): the test ROC AUC over the room's blocks, over those the agent has
not seen within 1.5 m at the snapshot (where search matters; an object seen from farther
shows on the map as an obstacle blob) and over those it has never seen (where only the
room's layout can tell), beside two references on
the same blocks: a constant prior (0.5) and a hand-made one, "next to a seen obstacle" (the
3 x 3 maximum of the obstacle channel). The run folder::

    config.json   the run's settings
    encoder/      the cavr_jax.semantic checkpoint (semantic_config.json, checkpoint/)
    metrics.json  the figures above, loss per epoch, timing
    curves.png    loss and test AUC per epoch
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cavr_jax import semantic as SM
from cavr_jax.mapping import MapState
from envs import env as E
from envs import truth
from eval import config as C
from eval import episode as EP
from eval.errors import UsageError
from eval.jobs.datasets import get_dataset
from eval.jobs.runner import batches_of, episode_keys
from train.metrics import roc_auc
from cavr_jax.atomic import write_atomic
from train.run_files import RunError, write_json

ENCODER_SUBDIR = "encoder"
DEFAULTS = {"episodes": 96, "snapshots": 8, "epochs": 30, "batch": 16, "lr": 1e-3}
NEAR = 1.5  # m: blocks seen from nearer than this are "seen up close" in the unseen AUC


def object_blocks(cfg: EP.EpisodeConfig, task: E.Task, shape) -> jax.Array:
    """(2, Lx, Ly) float32: 1 on the lattice blocks holding an object's centre (goal state);
    1 on the blocks whose centre lies inside the room (its floor-plan rectangles)."""
    centre, _ = truth.object_poses(cfg.layout(), task.goal_qpos)
    step = cfg.explore().lattice.stride * cfg.explore().map.cell_size
    ij = jnp.round(centre[:, :2] / step).astype(jnp.int32) + 1  # lattice a <-> 0.25 (a - 1)
    ok = task.fields["obj_valid"] & (ij >= 0).all(-1) & (ij < jnp.asarray(shape)).all(-1)
    ij = jnp.where(ok[:, None], ij, jnp.asarray(shape))
    obj = jnp.zeros(shape, jnp.float32).at[ij[:, 0], ij[:, 1]].set(1.0, mode="drop")
    cx = step * (jnp.arange(shape[0]) - 1.0)[:, None, None]
    cy = step * (jnp.arange(shape[1]) - 1.0)[None, :, None]
    r = task.fields["room_rects"]
    inside = ((cx >= r[:, 0]) & (cx < r[:, 2]) & (cy >= r[:, 1]) & (cy < r[:, 3])).any(-1)
    return jnp.stack([obj, inside.astype(jnp.float32)])


def _record(cfg: EP.EpisodeConfig):
    x = cfg.explore()

    def record(info):
        m = MapState(info["obstacle"], info["explored_free"], info["observation_distance"])
        return SM.block_inputs(m, x)

    return record


def collect(cfg: EP.EpisodeConfig, arrays: dict, n: int, snapshots: int, seed: int,
            batch: int = 8, progress: bool = True):
    """Block maps (N, Lx, Ly, C), targets and in-room masks (N, 2, Lx, Ly) and room index (N,)
    of ``snapshots``
    evenly spaced walkthrough steps of rooms 0..n-1."""
    steps = np.linspace(cfg.walk_steps / snapshots, cfg.walk_steps, snapshots).astype(int)
    params = EP.default_params()

    def one(task, key):
        rec = EP.walkthrough_records(cfg, params, task, key, _record(cfg))[steps]
        return rec, object_blocks(cfg, task, rec.shape[1:3])

    program = jax.jit(jax.vmap(one))
    xs, ys, rooms = [], [], []
    it = batches_of(n, batch)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="walkthroughs", unit="batch")
    for rows in it:
        pad = rows + [rows[-1]] * (batch - len(rows))
        tasks = E.tasks_from_dataset(arrays, pad)
        keys = episode_keys(seed, arrays["episode_id"][pad])
        x, y = jax.device_get(program(tasks, keys))
        k = len(rows)
        xs.append(x[:k].reshape((-1,) + x.shape[2:]))
        ys.append(np.repeat(y[:k], snapshots, axis=0))  # (k * snapshots, 2, Lx, Ly)
        rooms.append(np.repeat(np.asarray(rows), snapshots))
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(rooms)


def _loss(weights, config, x, y, pos_weight):
    logits = SM.object_logits(SM.SemanticParams(config, weights), x)
    target, inside = y[:, 0], y[:, 1]
    w = jnp.where(target > 0, pos_weight, 1.0) * inside
    return jnp.sum(w * optax.sigmoid_binary_cross_entropy(logits, target)) / jnp.sum(w)


@jax.jit
def _probabilities(params: SM.SemanticParams, x):
    return jax.nn.sigmoid(SM.object_logits(params, x))


def scores(params: SM.SemanticParams, x: np.ndarray) -> np.ndarray:
    """The network's probabilities of block maps (N, Lx, Ly, C) -> (N, Lx, Ly) (one jitted
    function for every call: each epoch's evaluation reuses its compile)."""
    return np.concatenate([np.asarray(_probabilities(params, x[i:i + 64]))
                           for i in range(0, len(x), 64)])


def near_obstacle(x: np.ndarray) -> np.ndarray:
    """The hand-made reference prior: 1 next to (3 x 3) a seen obstacle block."""
    ob = np.pad(x[..., 2], ((0, 0), (1, 1), (1, 1)))
    h, w = x.shape[1:3]
    return np.max([ob[:, i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=0)


def evaluate(params: SM.SemanticParams, x: np.ndarray, y: np.ndarray) -> dict:
    """Test AUCs of the network and the two references over the room's blocks, all of them
    and those not seen within NEAR."""
    p = scores(params, x)
    target, inside = y[:, 0], y[:, 1] > 0
    far = inside & (x[..., 3] > NEAR / SM.MO_CLIP)  # not seen within NEAR (1: never seen)
    never = inside & (x[..., 0] == 0)
    out = {}
    for name, s in (("network", p), ("near_obstacle", near_obstacle(x)),
                    ("constant", np.full(p.shape, 0.5))):
        out[name] = {"auc_all_blocks": roc_auc(s[inside], target[inside]),
                     "auc_unseen_blocks": roc_auc(s[far], target[far]),
                     "auc_never_seen_blocks": roc_auc(s[never], target[never])
                     if target[never].any() and not target[never].all() else None}
    out["test_maps"], out["room_blocks"] = int(len(x)), int(inside.sum())
    out["object_blocks"] = int(target[inside].sum())
    out["object_blocks_never_seen"] = int(target[never].sum())
    return out


def train_and_evaluate(out_dir, cfg: EP.EpisodeConfig, arrays: dict, episodes: int,
                       snapshots: int = DEFAULTS["snapshots"], epochs: int = DEFAULTS["epochs"],
                       seed: int = 0, config: SM.SemanticConfig = SM.SemanticConfig(),
                       batch: int = DEFAULTS["batch"], progress: bool = True) -> dict:
    """Collects the walkthrough maps, trains the network, writes the run folder; returns the
    metrics. RunError for a diverged run."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_config = {"episode_config": dataclasses.asdict(cfg), "episodes": episodes,
                  "snapshots": snapshots, "epochs": epochs, "seed": seed, "batch": batch,
                  "network": config.to_dict(), "optimizer": {"name": "adam", "lr": DEFAULTS["lr"]},
                  "walkthrough": cfg.agent, "split": "train"}
    write_json(out_dir / "config.json", run_config)
    t0 = time.perf_counter()
    x, y, rooms = collect(cfg, arrays, episodes, snapshots, seed, progress=progress)
    data_s = time.perf_counter() - t0
    test = rooms % 8 == 7
    if not test.any() or test.all():
        raise RunError(f"--episodes {episodes} leaves no training or no test room; give at "
                       "least 8.")
    xtr, ytr, xte, yte = x[~test], y[~test], x[test], y[test]
    pos = float((ytr[:, 0] * ytr[:, 1]).sum())
    pos_weight = float((ytr[:, 1].sum() - pos) / max(pos, 1.0))
    batch = min(batch, len(xtr))
    params = SM.init_semantic_model(config, seed)
    opt = optax.adam(DEFAULTS["lr"])
    opt_state = opt.init(params.weights)

    @jax.jit
    def step(weights, opt_state, xb, yb):
        loss, g = jax.value_and_grad(_loss)(weights, config, xb, yb, pos_weight)
        upd, opt_state = opt.update(g, opt_state, weights)
        return optax.apply_updates(weights, upd), opt_state, loss

    history = {"loss": [], "test_auc": [], "train_seconds": []}
    weights = params.weights
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=epochs, desc="training", unit="epoch")
    for epoch in range(epochs):
        order = np.random.default_rng([seed, epoch]).permutation(len(xtr))
        t1 = time.perf_counter()
        losses = []
        for i in range(0, len(order) - batch + 1, batch):
            idx = order[i:i + batch]
            weights, opt_state, loss = step(weights, opt_state, xtr[idx], ytr[idx])
            losses.append(loss)
        history["loss"].append(float(np.mean(jax.device_get(losses))))
        if not np.isfinite(history["loss"][-1]):
            raise RunError(f"Training diverged in epoch {epoch + 1} (the loss is not finite).")
        history["train_seconds"].append(time.perf_counter() - t1)
        p = scores(SM.SemanticParams(config, weights), xte)
        inside = yte[:, 1] > 0
        history["test_auc"].append(roc_auc(p[inside], yte[:, 0][inside]))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{history['loss'][-1]:.4f}", auc=f"{history['test_auc'][-1]:.3f}")
    if bar is not None:
        bar.close()
    params = SM.SemanticParams(config, weights)
    ev = evaluate(params, xte, yte)
    metrics = {"complete": True, "train_maps": int(len(xtr)), "test_maps": int(len(xte)),
               "train_rooms": int(len(np.unique(rooms[~test]))),
               "test_rooms": int(len(np.unique(rooms[test]))), "pos_weight": pos_weight,
               "loss_per_epoch": history["loss"], "test_auc_per_epoch": history["test_auc"],
               "test": ev, "parameters": SM.param_count(config),
               "timing": {"data_seconds": data_s,
                          "train_seconds": float(np.sum(history["train_seconds"])),
                          "device": jax.devices()[0].device_kind}}
    SM.save_semantic_model(out_dir / ENCODER_SUBDIR, params, metrics=metrics,
                           step=epochs)
    write_json(out_dir / "metrics.json", metrics)
    _plot(out_dir / "curves.png", history)
    return metrics


def _plot(path: Path, history: dict) -> None:
    """Loss and test AUC per epoch into a PNG (Agg backend), atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = np.arange(1, len(history["loss"]) + 1)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    a.plot(epochs, history["loss"], marker="o")
    a.set(xlabel="epoch", ylabel="train loss", title="weighted cross-entropy")
    b.plot(epochs, history["test_auc"], marker="o")
    b.axhline(0.5, color="grey", lw=0.8, ls="--")
    b.set(xlabel="epoch", ylabel="ROC AUC", ylim=(0.4, 1.0), title="test blocks")
    fig.suptitle("semantic search prior")
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=100))
    plt.close(fig)


def run(args) -> int:
    """``cavr train-semantic`` from parsed arguments (``eval.cli.main``)."""
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder.")
    cfg = C.episode_config("coverage", args.dataset, args.preset, {}, args.level)
    arrays, manifest = get_dataset(args.dataset, "train", args.episodes, args.seed, args.data,
                                   args.level)
    if manifest["family"] != args.dataset:
        raise UsageError(f"--data '{args.data}' holds a {manifest['family']} dataset, not "
                         f"{args.dataset}.")
    cfg = cfg.for_dataset(arrays)
    m = train_and_evaluate(out, cfg, arrays, args.episodes, args.snapshots, args.epochs,
                           args.seed, progress=not args.quiet)
    t = m["test"]
    print(f"test: {m['test_maps']} maps of {m['test_rooms']} held-out rooms; ROC AUC over "
          "the room's blocks: all / not seen within 1.5 m / never seen")
    for name in ("network", "near_obstacle", "constant"):
        never = t[name]["auc_never_seen_blocks"]
        print(f"  {name:14s} {t[name]['auc_all_blocks']:.4f} / "
              f"{t[name]['auc_unseen_blocks']:.4f} / "
              + ("n/a" if never is None else f"{never:.4f}"))
    print(f"wrote {out}")
    return 0


def main(argv=None) -> int:
    from eval.cli.main import main as cavr_main

    return cavr_main(["train-semantic", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
