"""Benchmark of the geometric encoder: training pairs/s and embedding clouds/s.

    cavr bench encoder [--json PATH] [--batch B] [--embed-batch E] [--reps R] [--tiny]

(its arguments: ``eval.cli.bench_args``)

Both figures time the jit-compiled program on synthetic clouds (the cost does not depend on
the coordinates: FPS, ball query and the MLPs have fixed shapes): one compiling call, one
warm-up call, then the median of ``reps`` timed calls, each ending in
``block_until_ready``. Training is ``train.train_encoder.make_train_step`` (forward and
backward of both clouds of each pair, Adam update); embedding is
``cavr_jax.pointnet2.encode_batch``.
"""

from __future__ import annotations

import resource
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cavr_jax.pointnet2 import (
    EncoderConfig,
    SetAbstractionConfig,
    encode_batch,
    init_encoder,
    param_count,
)
from eval.errors import UsageError
from train.run_files import write_json
from train.train_encoder import (
    DEFAULT_BATCH,
    STEPS_PER_CALL,
    epoch_chunks,
    make_optimizer,
    make_train_step,
    make_train_steps,
)

TINY = EncoderConfig(
    num_points=32,
    sa1=SetAbstractionConfig(8, 0.5, 4, (8, 8)),
    sa2=SetAbstractionConfig(4, 1.0, 4, (8,)),
    global_widths=(16,),
    head_widths=(16,),
    embed_dim=8,
)


def _host_clouds(rng: np.random.Generator, n: int, num_points: int) -> tuple[np.ndarray, ...]:
    """n random clouds of ~0.1 m with 20% of the points invalid (NumPy)."""
    points = (0.1 * rng.normal(size=(n, num_points, 3))).astype(np.float32)
    valid = rng.uniform(size=(n, num_points)) >= 0.2
    return points, valid


def _clouds(rng: np.random.Generator, n: int, num_points: int) -> tuple[jax.Array, jax.Array]:
    """``_host_clouds`` on the device."""
    points, valid = _host_clouds(rng, n, num_points)
    return jnp.asarray(points), jnp.asarray(valid)


def _time(fn, reps: int) -> tuple[float, float]:
    """(compile + first call seconds, median seconds of ``reps`` calls after a warm-up)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    jax.block_until_ready(fn())
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def _peak_device_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory statistics
        return None
    return None if not stats else stats.get("peak_bytes_in_use")


def measure(batch: int = DEFAULT_BATCH, embed_batch: int = 256, reps: int = 5,
            config: EncoderConfig | None = None, seed: int = 0) -> dict:
    """Times one training step and one embedding batch; returns the result record.

    Args:
      batch: pairs per training step; embed_batch: clouds per ``encode_batch`` call.
      reps: timed repetitions (median); config: the network (default EncoderConfig()).
      seed: seeds the parameters and the synthetic clouds.
    """
    config = config or EncoderConfig()
    rng = np.random.default_rng(seed)
    params = init_encoder(config, seed)
    optimizer = make_optimizer()
    step = make_train_step(config, optimizer)
    pa, va = _clouds(rng, batch, config.num_points)
    pb, vb = _clouds(rng, batch, config.num_points)
    label = jnp.asarray(np.arange(batch) % 2, jnp.int32)
    state = {"params": params, "opt": optimizer.init(params)}

    def train_once():
        state["params"], state["opt"], loss = step(
            state["params"], state["opt"], (pa, va, pb, vb, label))
        return loss

    train_first, train_median = _time(train_once, reps)
    feeds = _feeds(config, optimizer, state, step, batch, reps, rng)
    points, valid = _clouds(rng, embed_batch, config.num_points)
    embed_first, embed_median = _time(
        lambda: encode_batch(state["params"], config, points, valid), reps)
    dev = jax.devices()[0]
    return {
        "device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__,
        "batch": batch, "embed_batch": embed_batch, "reps": reps,
        "num_points": config.num_points, "params": param_count(config),
        "train_pairs_per_s": batch / train_median, "train_step_s": train_median,
        "train_compile_s": train_first, **feeds,
        "embed_clouds_per_s": embed_batch / embed_median, "embed_batch_s": embed_median,
        "embed_compile_s": embed_first,
        "peak_device_bytes": _peak_device_bytes(),
        "host_peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }


def _feeds(config, optimizer, state, step, batch: int, reps: int, rng) -> dict:
    """Pairs/s of ``STEPS_PER_CALL`` training steps fed two ways, side by side: a Python loop
    that gathers each batch on the host and sends it (how ``train_encoder`` fed its steps
    until session 20), and ``make_train_steps``' scan over pairs held on the device (how it
    feeds them now). Same pool of ``STEPS_PER_CALL * batch`` pairs, same shuffled order."""
    n = STEPS_PER_CALL * batch
    pa, va = _host_clouds(rng, n, config.num_points)
    pb, vb = _host_clouds(rng, n, config.num_points)
    label = (np.arange(n) % 2).astype(np.int32)
    pool = (pa, va, pb, vb, label)
    [(order, live)] = epoch_chunks(rng.permutation(n), batch, STEPS_PER_CALL)

    def host_loop():
        losses = []
        for idx in order:
            host = tuple(a[idx] for a in pool)
            state["params"], state["opt"], loss = step(
                state["params"], state["opt"], jax.tree.map(jnp.asarray, host))
            losses.append(loss)
        return jax.device_get(losses)

    data = jax.device_put(pool)
    steps = make_train_steps(config, optimizer)

    def device_scan():
        state["params"], state["opt"], losses = steps(
            state["params"], state["opt"], data, order, live)
        return losses

    _, loop_s = _time(host_loop, reps)
    scan_first, scan_s = _time(device_scan, reps)
    return {"steps_per_call": STEPS_PER_CALL,
            "host_loop_pairs_per_s": n / loop_s, "device_scan_pairs_per_s": n / scan_s,
            "device_scan_compile_s": scan_first}


def run(args) -> int:
    """``cavr bench encoder`` from parsed arguments (``eval.cli.bench_args``): prints the
    figures and, with ``--json``, writes the record."""
    if args.json is not None and Path(args.json).is_dir():
        raise UsageError(f"--json {args.json} is a folder, not a file path.")
    record = measure(args.batch, args.embed_batch, args.reps, TINY if args.tiny else None)
    print(f"device {record['device']}, {record['params']} parameters, "
          f"{record['num_points']} points per cloud")
    print(f"training: {record['train_pairs_per_s']:.1f} pairs/s (batch {args.batch}, "
          f"median {record['train_step_s'] * 1e3:.1f} ms/step)")
    print(f"fed {record['steps_per_call']} steps at a time: host loop "
          f"{record['host_loop_pairs_per_s']:.1f} pairs/s, device scan "
          f"{record['device_scan_pairs_per_s']:.1f} pairs/s (what train-encoder runs)")
    print(f"embedding: {record['embed_clouds_per_s']:.1f} clouds/s (batch {args.embed_batch})")
    if args.json is not None:
        write_json(Path(args.json), record)
        print(f"wrote {args.json}")
    return 0
