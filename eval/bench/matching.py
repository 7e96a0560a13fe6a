"""Benchmark the batched assignment solvers against scipy's exact optimum.

For every weight family, size and shape it draws ``--problems`` random problems, solves them in
one vmapped, jitted call per method, and reports how often each method reaches the exact optimum
(total weight within ``--tol`` of ``scipy.optimize.linear_sum_assignment(maximize=True)``), the
mean relative gap, and the time per batch (the first call, which compiles, apart).

Usage::

    cavr bench matching --problems 500 --size 8 --json out.json
    cavr bench matching --problems 200 --size 4 8 16
"""

from __future__ import annotations

import functools
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linear_sum_assignment

from cavr_jax.matching import assign, matching_weights
from eval.jobs.files import write_bytes_atomic

METHODS = {
    "hungarian": {"method": "hungarian"},
    "sinkhorn": {"method": "sinkhorn"},
    "sinkhorn_bare": {"method": "sinkhorn", "swaps": 0},
    "auction": {"method": "auction"},
}
FAMILIES = ("uniform", "cosine", "planted")


def draw(family: str, rng: np.random.Generator, batch: int, rows: int, cols: int) -> np.ndarray:
    """(batch, rows, cols) float32 weights in [-2, 2].

    ``uniform``: i.i.d. uniform. ``cosine``: cos(geo) + cos(vis) of random 4-d embeddings, the
    agent's weight formula (``matching_weights(mode="both")``), many near-ties. ``planted``: the
    same, but each moved entity has a noisy copy among the protruding ones, as a real change
    would give.
    """
    if family == "uniform":
        return rng.uniform(-2.0, 2.0, (batch, rows, cols)).astype(np.float32)
    dim = 4 if family == "cosine" else 16
    gm, vm = rng.normal(size=(batch, rows, dim)), rng.normal(size=(batch, rows, dim))
    gp, vp = rng.normal(size=(batch, cols, dim)), rng.normal(size=(batch, cols, dim))
    if family == "planted":
        k = min(rows, cols)
        for b in range(batch):  # setup only, not timed
            src, dst = rng.permutation(rows)[:k], rng.permutation(cols)[:k]
            gp[b, dst] = gm[b, src] + rng.normal(size=(k, dim))
            vp[b, dst] = vm[b, src] + rng.normal(size=(k, dim))
    args = (jnp.asarray(x, jnp.float32) for x in (gm, gp, vm, vp))
    return np.asarray(_WEIGHTS(*args))


_WEIGHTS = jax.jit(jax.vmap(functools.partial(matching_weights, mode="both")))
_SOLVERS = {
    name: jax.jit(jax.vmap(functools.partial(assign, **kw))) for name, kw in METHODS.items()
}


def reference(w: np.ndarray) -> np.ndarray:
    """(batch,) scipy optimal totals, in float64 on the same float32 weights."""
    tot = np.empty(len(w))
    for b, wb in enumerate(w.astype(np.float64)):
        i, j = linear_sum_assignment(wb, maximize=True)
        tot[b] = wb[i, j].sum()
    return tot


def totals(w: np.ndarray, r2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(batch,) totals of row->col assignments, and whether each is one-to-one and complete."""
    b, r, c = w.shape
    m = r2c >= 0
    vals = np.where(
        m,
        np.take_along_axis(w.astype(np.float64), np.maximum(r2c, 0)[..., None], axis=2)[..., 0],
        0.0,
    )
    ok = np.array([len(set(x[x >= 0].tolist())) == (x >= 0).sum() == min(r, c) for x in r2c])
    return vals.sum(1), ok


def _timed(fn, *args, repeats=3):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first_call_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return np.asarray(out), first_call_s, best


def bench(problems: int, sizes: list[int], seed: int, tol: float) -> list[dict]:
    """One record per (family, shape, method)."""
    rng = np.random.default_rng(seed)
    records = []
    for size in sizes:
        half = max(1, size // 2)
        for rows, cols in dict.fromkeys([(size, size), (half, size), (size, half)]):
            for family in FAMILIES:
                w = draw(family, rng, problems, rows, cols)
                ref = reference(w)
                rv = jnp.ones((problems, rows), bool)
                cv = jnp.ones((problems, cols), bool)
                for name, fn in _SOLVERS.items():
                    r2c, first_call_s, run_s = _timed(fn, jnp.asarray(w), rv, cv)
                    tot, ok = totals(w, r2c)
                    gap = ref - tot
                    rel = gap / np.maximum(np.abs(ref), 1e-6)
                    records.append(
                        {
                            "family": family,
                            "rows": rows,
                            "cols": cols,
                            "method": name,
                            "problems": problems,
                            "optimum_rate": float(np.mean(np.abs(gap) <= tol)),
                            "mean_rel_gap": float(np.mean(rel)),
                            "max_abs_gap": float(np.max(gap)),
                            "valid_rate": float(np.mean(ok)),
                            "batch_s": run_s,
                            "first_call_s": first_call_s,
                            "us_per_problem": 1e6 * run_s / problems,
                        }
                    )
    return records


def _table(records: list[dict]) -> str:
    head = (
        f"{'family':8s} {'shape':>7s} {'method':14s} {'optimum':>8s} {'rel_gap':>9s} "
        f"{'valid':>6s} {'batch_ms':>9s} {'first_call_s':>9s}"
    )
    lines = [head, "-" * len(head)]
    for r in records:
        lines.append(
            f"{r['family']:8s} {r['rows']:>3d}x{r['cols']:<3d} {r['method']:14s} "
            f"{r['optimum_rate']:8.3f} {r['mean_rel_gap']:9.2e} {r['valid_rate']:6.3f} "
            f"{1e3 * r['batch_s']:9.2f} {r['first_call_s']:9.2f}"
        )
    return "\n".join(lines)


def run(args) -> int:
    """`cavr bench matching` from parsed arguments (`eval.cli.bench_args`): prints the table
    and, with `--json`, writes the records."""
    records = bench(args.problems, args.size, args.seed, args.tol)
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}; {args.problems} problems "
        f"per row; optimum = total within {args.tol:g} of scipy"
    )
    print(_table(records))
    if args.json:
        options = {k: getattr(args, k) for k in ("problems", "size", "seed", "tol", "json")}
        payload = {
            "args": options,
            "backend": jax.devices()[0].platform,
            "jax": jax.__version__,
            "records": records,
        }
        write_bytes_atomic(args.json, (json.dumps(payload, indent=1) + "\n").encode())
        print(f"wrote {args.json}")
    return 0
