"""`cavr eval`: run an agent over a split and score it with the RoomR metrics.

Until the CAVR agent lands (agent issues), the only agent is `null`: RoomR's do-nothing
baseline, whose end state is the shuffled start state. The metrics are computed batched in
JAX from ground truth, exactly as for any other agent.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import metrics as mt
from envs import template as tp
from envs import truth
from eval.files import write_json_atomic
from eval.errors import UsageError
from eval.datasets import check_writable, get_dataset

AGENTS = ("null",)
METRIC_KEYS = ("success", "fixed_strict", "energy_remaining", "misplaced")


@functools.lru_cache(maxsize=None)
def batched_metrics(family: str):
    """jit(vmap(metrics)) over episodes: (fields, goal_q, start_q, end_q) -> dict."""
    _, lay = tp.template_model(family)

    def one(fields, goal_q, start_q, end_q):
        g = truth.metric_state(lay, fields, goal_q)
        return mt.compute_metrics(g, truth.metric_state(lay, fields, start_q),
                                  truth.metric_state(lay, fields, end_q))

    return jax.jit(jax.vmap(one))


def episode_fields(arrays: dict) -> dict:
    s = arrays["scene_index"]
    return {k: jnp.asarray(arrays[k][s]) for k in ("obj_half", "obj_valid", "open_valid",
                                                   "open_qmax")}


def mean_ci(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": None, "ci95": None, "n": 0}
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0.0
    return {"mean": float(x.mean()), "ci95": [float(x.mean() - half), float(x.mean() + half)],
            "n": int(len(x))}


def run(args) -> int:
    if args.agent not in AGENTS:
        raise UsageError(f"Unknown agent '{args.agent}'; known: {', '.join(AGENTS)}.")
    config = {"command": "eval", "dataset": args.dataset, "split": args.split,
              "episodes": args.episodes, "seed": args.seed, "agent": args.agent,
              "data": args.data}
    cfg_path = os.path.join(args.out, "config.json")
    if os.path.exists(cfg_path):
        with open(cfg_path) as fh:
            try:
                old = json.load(fh)
            except ValueError:
                old = None
        if old != config:
            raise UsageError(f"Run folder '{args.out}' holds a run with a different config; "
                             "choose another --out.")
    check_writable(args.out)
    arrays, manifest = get_dataset(args.dataset, args.split, args.episodes, args.seed, args.data)
    family = manifest["family"]
    n = args.episodes or manifest["num_episodes"]
    arrays = {k: (v[:n] if k in ("episode_id", "scene_index", "episode_index", "start_qpos",
                                 "agent_start", "moved", "open_changed", "start_energy",
                                 "explore_budget", "nav_budget") else v)
              for k, v in arrays.items()}
    write_json_atomic(cfg_path, config)

    fields = episode_fields(arrays)
    goal_q = jnp.asarray(arrays["goal_qpos"][arrays["scene_index"]])
    start_q = jnp.asarray(arrays["start_qpos"])
    end_q = start_q  # the null agent leaves the room as it found it
    fn = batched_metrics(family)
    t0 = time.perf_counter()
    compiled = fn.lower(fields, goal_q, start_q, end_q).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(fields, goal_q, start_q, end_q))
    run_s = time.perf_counter() - t0
    out = {k: np.asarray(v) for k, v in out.items()}

    rows = []
    for e in range(n):
        rows.append({
            "episode_id": int(arrays["episode_id"][e]),
            "changes": int(arrays["moved"][e].sum() + arrays["open_changed"][e].sum()),
            "area": float(arrays["area"][arrays["scene_index"][e]]),
            **{k: float(out[k][e]) for k in METRIC_KEYS},
            "start_energy": float(out["start_energy_total"][e]),
            "end_energy": float(out["end_energy_total"][e]),
            "steps_walkthrough": 0, "steps_unshuffle": 0,
        })
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    tmp = os.path.join(args.out, "episodes.csv.tmp")
    with open(tmp, "w") as fh:
        fh.write(buf.getvalue())
    os.replace(tmp, os.path.join(args.out, "episodes.csv"))
    metrics = {f"unshuffle/{k}": mean_ci([r[k] for r in rows]) for k in METRIC_KEYS}
    metrics["eval/episodes"] = n
    metrics["eval/episodes_per_s"] = n / max(run_s, 1e-9)
    metrics["eval/compile_s"] = compile_s
    metrics["eval/device"] = str(jax.devices()[0].device_kind)
    write_json_atomic(os.path.join(args.out, "metrics.json"), metrics)
    print(f"{args.agent} agent on {family}/{args.split}, {n} episodes -> {args.out}")
    for k in METRIC_KEYS:
        m = metrics[f"unshuffle/{k}"]
        ci = "" if m["ci95"] is None else f"  [{m['ci95'][0]:.3f}, {m['ci95'][1]:.3f}]"
        print(f"  {k:18s} {m['mean'] if m['mean'] is not None else float('nan'):.3f}{ci}")
    return 0
