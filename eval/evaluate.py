"""`cavr eval`: run an agent over a split in batches and score it with the RoomR metrics.

Agents: `cavr` (default), `coverage` (exploration ablation), `oracle` (true changes, same
executor) run the one compiled episode program (`eval.episode`); `null` is RoomR's
do-nothing baseline (end state = shuffled start state). Batches are written to
`partial/` as they finish, so a killed run resumes where it stopped when rerun with the same
arguments; `episodes.csv` and `metrics.json` are assembled at the end (temporary name, then
rename).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import glob
import io
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from envs import env as E
from envs import metrics as mt
from envs import template as tp
from envs import truth
from eval import episode as EP
from eval.datasets import check_writable, get_dataset
from eval.errors import UsageError
from eval.files import write_bytes_atomic, write_json_atomic

AGENTS = ("cavr", "coverage", "oracle", "null")
METRIC_KEYS = ("success", "fixed_strict", "energy_remaining", "misplaced")
EPISODE_COLUMNS = ("episode_id", "changes", "area", "success", "fixed_strict", "misplaced",
                   "energy_remaining", "start_energy", "end_energy", "steps_walkthrough",
                   "steps_unshuffle", "steps_rearrange", "coverage", "objects_seen_close",
                   "objects_seen", "entities_moved", "entities_protruding", "entities_dropped",
                   "matches", "picked", "placed", "opened", "aligned_frames", "overflow_moved",
                   "overflow_protruding")
QUICK = {"resolution": 24, "walk_steps": 80, "unshuffle_steps": 80, "rearrange_steps": 150,
         "diff_capacity": 1024, "settle_steps": 60}


def parse_sets(items) -> tuple[dict, dict]:
    """--set key=value pairs -> (traced params, static config overrides)."""
    params, static = {}, {}
    fields = {f.name: f for f in dataclasses.fields(EP.EpisodeConfig)}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"--set expects key=value, got '{item}'.")
        key, value = item.split("=", 1)
        if key in EP.PARAM_NAMES:
            try:
                params[key] = float(value) if key != "dbscan_min_samples" else int(value)
            except ValueError:
                raise UsageError(f"--set {key} needs a number, got '{value}'.") from None
        elif key in fields and key != "agent":
            kind = type(getattr(EP.EpisodeConfig(), key))
            try:
                static[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else \
                    kind(value)
            except ValueError:
                raise UsageError(f"--set {key} needs a {kind.__name__}, got '{value}'.") from None
        else:
            known = ", ".join(list(EP.PARAM_NAMES) + [k for k in fields if k != "agent"])
            raise UsageError(f"Unknown parameter '{key}'; known: {known}.")
    return params, static


def make_params(values: dict) -> EP.Params:
    p = EP.default_params()._asdict()
    for k, v in values.items():
        p[k] = jnp.asarray(v, jnp.asarray(p[k]).dtype)
    return EP.Params(**p)


def load_encoder_params(path):
    from cavr_jax import encoder_io

    default = os.path.join(os.path.dirname(encoder_io.__file__), "checkpoints", "default")
    path = path or default
    if not os.path.exists(path) and path == default:
        return None, None  # no shipped checkpoint in this checkout: random-free visual-only
    cfg, params = encoder_io.load_encoder(path)
    return cfg, params


@functools.lru_cache(maxsize=None)
def _null_metrics():
    lay = tp.template_model("roomr")[1]

    def one(task):
        g = truth.metric_state(lay, task.fields, task.goal_qpos)
        s = truth.metric_state(lay, task.fields, task.start_qpos)
        return mt.compute_metrics(g, s, s)

    return jax.jit(jax.vmap(one))


def mean_ci(x, lo=0.0, hi=None) -> dict:
    """Mean and a normal-approximation 95% interval, clipped to the metric's range."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": None, "ci95": None, "n": 0}
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0.0
    a, b = x.mean() - half, x.mean() + half
    a = a if lo is None else max(a, lo)
    b = b if hi is None else min(b, hi)
    return {"mean": float(x.mean()), "ci95": [float(a), float(b)], "n": int(len(x))}


def _rows(arrays, rows, out) -> list[dict]:
    res = []
    for j, e in enumerate(rows):
        r = {"episode_id": int(arrays["episode_id"][e]),
             "changes": int(arrays["moved"][e].sum() + arrays["open_changed"][e].sum()),
             "area": float(arrays["area"][arrays["scene_index"][e]])}
        for k in EPISODE_COLUMNS[3:]:
            r[k] = float(np.asarray(out[k])[j]) if k in out else float("nan")
        res.append(r)
    return res


def run(args) -> int:
    if args.agent not in AGENTS:
        raise UsageError(f"Unknown agent '{args.agent}'; known: {', '.join(AGENTS)}.")
    from envs.dataset import check_request

    check_request(args.dataset, args.split, args.episodes)
    if args.dataset != "roomr":
        raise UsageError(f"The episode program runs the roomr template; got --dataset "
                         f"'{args.dataset}' (mrmir evaluation is not available yet).")
    params_over, static_over = parse_sets(args.set)
    static = dict(QUICK if args.preset == "quick" else {}, **static_over)
    cfg = dataclasses.replace(EP.EpisodeConfig(agent=args.agent if args.agent != "null"
                                               else "cavr"), **static)
    config = {"command": "eval", "dataset": args.dataset, "split": args.split,
              "episodes": args.episodes, "seed": args.seed, "agent": args.agent,
              "data": args.data, "batch": args.batch, "encoder": args.encoder,
              "params": params_over, "episode_config": dataclasses.asdict(cfg)}
    cfg_path = os.path.join(args.out, "config.json")
    if os.path.exists(cfg_path):
        try:
            with open(cfg_path) as fh:
                old = json.load(fh)
        except ValueError:
            old = None
        if old != json.loads(json.dumps(config)):
            raise UsageError(f"Run folder '{args.out}' holds a run with a different config; "
                             "choose another --out.")
    check_writable(args.out)
    arrays, manifest = get_dataset(args.dataset, args.split, args.episodes, args.seed, args.data)
    n = args.episodes or manifest["num_episodes"]
    write_json_atomic(cfg_path, config)
    part_dir = os.path.join(args.out, "partial")
    os.makedirs(part_dir, exist_ok=True)

    enc_cfg, enc_params = (None, None)
    if args.agent in ("cavr", "coverage"):
        enc_cfg, enc_params = load_encoder_params(args.encoder)
        if enc_params is None:
            cfg = dataclasses.replace(cfg, use_encoder=False)
    params = make_params(params_over)
    batches = [list(range(s, min(s + args.batch, n))) for s in range(0, n, args.batch)]
    compile_s, run_s = 0.0, 0.0
    program = None
    for b, rows in enumerate(tqdm(batches, desc=f"eval {args.agent}", unit="batch")):
        path = os.path.join(part_dir, f"batch_{b:05d}.json")
        if os.path.exists(path):
            continue
        pad = rows + [rows[-1]] * (args.batch - len(rows))  # one shape for every batch
        tasks = E.tasks_from_dataset(arrays, pad)
        if args.agent == "null":
            t0 = time.perf_counter()
            out = jax.block_until_ready(_null_metrics()(tasks))
            out = dict(out, start_energy=out["start_energy_total"],
                       end_energy=out["end_energy_total"])
            run_s += time.perf_counter() - t0
        else:
            keys = jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(args.seed), e))(
                jnp.asarray(arrays["episode_id"][pad]))
            fn = EP.episode_program(cfg)
            if program is None:
                t0 = time.perf_counter()
                program = fn.lower(params, tasks, enc_params, keys).compile()
                compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            out = jax.block_until_ready(program(params, tasks, enc_params, keys))
            run_s += time.perf_counter() - t0
        rows_out = _rows(arrays, rows, {k: np.asarray(v)[: len(rows)] for k, v in out.items()})
        write_json_atomic(path, {"rows": rows_out, "seconds": time.perf_counter() - t0})

    all_rows = []
    for path in sorted(glob.glob(os.path.join(part_dir, "batch_*.json"))):
        with open(path) as fh:
            all_rows += json.load(fh)["rows"]
    all_rows.sort(key=lambda r: r["episode_id"])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(EPISODE_COLUMNS))
    w.writeheader()
    w.writerows(all_rows)
    write_bytes_atomic(os.path.join(args.out, "episodes.csv"), buf.getvalue().encode())
    upper = {"success": 1.0, "fixed_strict": 1.0, "energy_remaining": None, "misplaced": None}
    metrics = {f"unshuffle/{k}": mean_ci([r[k] for r in all_rows], 0.0, upper[k])
               for k in METRIC_KEYS}
    for k in ("objects_seen_close", "steps_walkthrough", "matches"):
        metrics[f"walkthrough/{k}" if k != "matches" else "match/matches"] = mean_ci(
            [r[k] for r in all_rows])
    metrics["eval/episodes"] = len(all_rows)
    metrics["eval/episodes_per_s"] = (len(all_rows) / run_s) if run_s > 0 else None
    metrics["eval/compile_s"] = compile_s
    metrics["eval/device"] = str(jax.devices()[0].device_kind)
    metrics["eval/encoder"] = None if enc_cfg is None else (args.encoder or "shipped default")
    write_json_atomic(os.path.join(args.out, "metrics.json"), metrics)
    print(f"{args.agent} agent on {args.dataset}/{args.split}, {len(all_rows)} episodes "
          f"-> {args.out}")
    for k in METRIC_KEYS:
        m = metrics[f"unshuffle/{k}"]
        ci = "" if m["ci95"] is None else f"  [{m['ci95'][0]:.3f}, {m['ci95'][1]:.3f}]"
        mean = float("nan") if m["mean"] is None else m["mean"]
        print(f"  {k:18s} {mean:.3f}{ci}")
    return 0
