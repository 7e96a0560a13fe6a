"""Resumable batched runs shared by `cavr eval`, `cavr sweep` and `cavr ablate`.

A run folder holds `config.json` (what was asked) and `partial/<name>_NNNNN.json` (the rows of
each finished batch, written atomically). A rerun with the same config skips the finished
batches, so a killed run loses at most the batch in flight and never counts an episode twice;
the results (`episodes.csv`, `metrics.json`, ...) are assembled from the partial files at the
end, each under a temporary name and then renamed.
"""

from __future__ import annotations

import csv
import fcntl
import glob
import io
import json
import os
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from envs import env as E
from eval.errors import UsageError
from eval.jobs.files import remove_stale_temps, write_bytes_atomic, write_json_atomic
from eval.jobs.program_cache import compile_cached


def claim_run_folder(out: str, config: dict) -> None:
    """Writes `config.json`, or checks that the folder's config is the same (resume)."""
    from eval.jobs.datasets import check_writable

    path = os.path.join(out, "config.json")
    if os.path.exists(path):
        try:
            with open(path) as fh:
                old = json.load(fh)
        except ValueError:
            old = None
        if old != json.loads(json.dumps(config)):
            raise UsageError(f"Run folder '{out}' holds a run with a different config; "
                             "choose another --out.")
    check_writable(out)
    for folder in (out, os.path.join(out, "partial")):  # left by a run killed mid-write
        remove_stale_temps(folder)
    write_json_atomic(path, config)


def episode_keys(seed: int, episode_ids) -> jax.Array:
    """One PRNG key per episode, a function of the seed and the episode id only."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.asarray(episode_ids))


def batches_of(n: int, batch: int) -> list[list[int]]:
    return [list(range(s, min(s + batch, n))) for s in range(0, n, batch)]


_CACHE_HIT = "/jax/compilation_cache/cache_hits"  # the event JAX records for a cache load


def _compile(program, inputs, desc: str, program_id: tuple | None = None):
    """`program.lower(*inputs).compile()`, saying on stderr what it is doing (the first
    compile takes tens of seconds on a CPU) and how long it took, and whether it came from
    JAX's persistent compilation cache (`eval.cli.main.enable_compile_cache`). With a
    `program_id` the lowered program is kept on disk too (`eval.jobs.program_cache`), so a
    warm run neither traces nor lowers it; a program with its own `compile_cached(inputs)`
    (`eval.chained.SplitProgram`, the five stages) keeps its lowered stages itself."""
    cache = bool(jax.config.jax_compilation_cache_dir)
    note = ("slow the first time on this machine with these settings; cached afterwards"
            if cache else "the compilation cache is off: slow every time")
    tqdm.write(f"{desc}: compiling the episode program ({note}) ...", file=sys.stderr)
    hits = []

    def listen(event, **_):
        if event == _CACHE_HIT:
            hits.append(event)

    jax.monitoring.register_event_listener(listen)
    t0 = time.perf_counter()
    try:
        compiled, lowered = (program.compile_cached(inputs) if hasattr(program, "compile_cached")
                             else compile_cached(program, inputs, program_id))
    finally:
        jax.monitoring.unregister_event_listener(listen)
    how = "loaded from the compilation cache" if hits else "compiled"
    if lowered == "loaded":
        how += " (the lowered program from the program cache: not traced)"
    tqdm.write(f"{desc}: {how} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return compiled


_DEVICE_TURN = []  # the open lock file, once this process has its turn on the device


def take_device_turn() -> float:
    """With ``$CAVR_DEVICE_LOCK`` naming a file, waits for that file's lock and keeps it until
    the process ends; returns the seconds waited. Runs that share one accelerator then
    compile side by side (on the host) but run one at a time: XLA keeps the device memory a
    run has grown until its process exits, so two runs at once could add up past the card
    (`eval.cli.main` turns XLA's preallocation off under this variable, so that a run
    still compiling holds none)."""
    path = os.environ.get("CAVR_DEVICE_LOCK")
    if not path or _DEVICE_TURN:
        return 0.0
    t0 = time.perf_counter()
    fh = open(path, "a")
    fcntl.flock(fh, fcntl.LOCK_EX)  # the OS lets go of it when the process ends
    _DEVICE_TURN.append(fh)
    return time.perf_counter() - t0


def run_batches(program: Callable, params, arrays: dict, n: int, batch: int, seed: int,
                models, part_dir: str, rows_fn: Callable, desc: str, name: str = "batch",
                place: Callable | None = None, batch_ids=None,
                program_id: tuple | None = None) -> dict:
    """Runs `program(params, tasks, models, keys)` over dataset rows 0..n-1 in batches.

    Every batch has the same shape (the last one is padded with its final row, whose results
    are dropped), so the program compiles once. `rows_fn(rows, out)` turns a batch's outputs
    (numpy, padding removed along the rooms axis, which is the last leading axis) into result
    rows. `place(tree)` puts the inputs on devices (sharding); `batch_ids` limits the run to
    some batches (a host's share). `program_id`, the program factory's name and static
    arguments, lets the lowered program be kept on disk (`eval.jobs.program_cache`; give it
    only for the factory's own program, not a sharded wrapper). Returns timing figures.
    """
    os.makedirs(part_dir, exist_ok=True)
    all_batches = batches_of(n, batch)
    ids = range(len(all_batches)) if batch_ids is None else batch_ids
    compile_s, run_s, ran = 0.0, 0.0, 0
    compiled = None
    place = place or (lambda t: t)
    for b in tqdm(list(ids), desc=desc, unit="batch"):
        path = os.path.join(part_dir, f"{name}_{b:05d}.json")
        if os.path.exists(path):
            continue
        rows = all_batches[b]
        pad = rows + [rows[-1]] * (batch - len(rows))  # one shape for every batch
        tasks = E.tasks_from_dataset(arrays, pad)
        keys = episode_keys(seed, arrays["episode_id"][pad])
        inputs = place((params, tasks, models, keys))
        if compiled is None:
            t0 = time.perf_counter()
            compiled = (_compile(program, inputs, desc, program_id)
                        if hasattr(program, "lower") else program)
            compile_s = time.perf_counter() - t0
            waited = take_device_turn()
            if waited > 1:
                tqdm.write(f"{desc}: waited {waited:.0f} s for the device "
                           "($CAVR_DEVICE_LOCK)", file=sys.stderr)
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*inputs))
        dt = time.perf_counter() - t0
        run_s += dt
        ran += len(rows)
        out = {k: np.asarray(v)[..., : len(rows)] for k, v in jax.device_get(out).items()}
        write_json_atomic(path, {"rows": rows_fn(rows, out), "seconds": dt})
    return {"compile_s": compile_s, "run_s": run_s, "episodes_run": ran}


def collect_rows(part_dir: str, name: str = "batch") -> list[dict]:
    rows = []
    for path in sorted(glob.glob(os.path.join(part_dir, f"{name}_*.json"))):
        with open(path) as fh:
            rows += json.load(fh)["rows"]
    return rows


def write_csv_atomic(path: str, rows: list[dict], columns) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(path, buf.getvalue().encode())
