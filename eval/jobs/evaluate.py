"""`cavr eval`: run an agent over a split in batches and score it with the RoomR metrics.

Agents: `cavr` (default), `coverage` (exploration ablation), `category` (matching within
ground-truth shape families), `oracle` (true changes, same executor) run the one compiled
episode program (`eval.episode`) on `roomr` or `mrmir`; `null` is RoomR's
do-nothing baseline (end state = shuffled start state). Batches are written to
`partial/` as they finish, so a killed run resumes where it stopped when rerun with the same
arguments; `episodes.csv` and `metrics.json` are assembled at the end (temporary name, then
rename).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
from envs import metrics as mt
from envs import truth
from eval import episode as EP
from eval.scale import multihost
from eval.scale import sharding
from eval.jobs.datasets import get_dataset
from eval.errors import UsageError
from eval.jobs.files import write_json_atomic
from eval.jobs.runner import (batches_of, claim_run_folder, collect_rows, mean_ci, run_batches,
                         write_csv_atomic)

AGENTS = EP.AGENTS + ("null",)
METRIC_KEYS = ("success", "fixed_strict", "energy_remaining", "misplaced")
METRIC_UPPER = {"success": 1.0, "fixed_strict": 1.0, "energy_remaining": None, "misplaced": None}
EPISODE_COLUMNS = ("episode_id", "changes", "area", "success", "fixed_strict", "misplaced",
                   "energy_remaining", "start_energy", "end_energy", "steps_walkthrough",
                   "steps_unshuffle", "steps_rearrange", "coverage", "objects_seen_close",
                   "objects_seen", "entities_moved", "entities_protruding", "entities_dropped",
                   "matches", "picked", "placed", "opened", "aligned_frames", "overflow_moved",
                   "overflow_protruding")
# Stage lengths and frame size per (family, preset); `--set` overrides any of them.
PRESETS = {
    ("roomr", "quick"): {"resolution": 24, "walk_steps": 80, "unshuffle_steps": 80,
                         "rearrange_steps": 150, "diff_capacity": 1024, "settle_steps": 60},
    ("roomr", "full"): {},
    ("mrmir", "quick"): {"resolution": 24, "walk_steps": 150, "unshuffle_steps": 150,
                         "rearrange_steps": 250, "diff_capacity": 2048, "settle_steps": 60},
    ("mrmir", "full"): {"walk_steps": 800, "unshuffle_steps": 800, "rearrange_steps": 600,
                        "diff_capacity": 4096},
}


# Allowed ranges of the traced parameters: (low, high, low inclusive).
PARAM_RANGES = {"epsilon_d": (0.0, None, False), "change_threshold": (0.0, None, True),
                "dbscan_eps": (0.0, None, False), "dbscan_min_samples": (1, None, True),
                "min_weight": (None, None, True), "label_noise": (0.0, 1.0, True),
                "match_weights": (0, len(EP.MATCH_MODES) - 1, True)}


def parse_param_value(key: str, text: str, flag: str = "--set"):
    """One traced parameter's value from text (match_weights also takes a mode name)."""
    text = text.strip()
    if key == "match_weights" and text in EP.MATCH_MODES:
        return EP.MATCH_MODES.index(text)
    kind = int if key in EP.INT_PARAMS else float
    try:
        v = kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        if key == "match_weights":
            what = f"one of {', '.join(EP.MATCH_MODES)} (or 0-{len(EP.MATCH_MODES) - 1})"
        raise UsageError(f"{flag} {key} needs {what}, got '{text}'.") from None
    lo, hi, inclusive = PARAM_RANGES[key]
    if (lo is not None and (v < lo or (v == lo and not inclusive))) or \
            (hi is not None and v > hi) or (kind is float and v != v):
        rng = f"{'>=' if inclusive else '>'} {lo}" if hi is None else f"between {lo} and {hi}"
        raise UsageError(f"{flag} {key} must be {rng}, got {text}.")
    return v


NOT_SETTABLE = ("agent", "family", "render_capacity")  # flags, or derived from the dataset


def parse_sets(items) -> tuple[dict, dict]:
    """--set key=value pairs -> (traced params, static config overrides)."""
    params, static = {}, {}
    fields = {f.name: f for f in dataclasses.fields(EP.EpisodeConfig)}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"--set expects key=value, got '{item}'.")
        key, value = item.split("=", 1)
        if key in EP.PARAM_NAMES:
            params[key] = parse_param_value(key, value)
        elif key in fields and key not in NOT_SETTABLE:
            kind = type(getattr(EP.EpisodeConfig(), key))
            try:
                static[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else \
                    kind(value)
            except ValueError:
                raise UsageError(f"--set {key} needs a {kind.__name__}, got '{value}'.") from None
            if kind is int and static[key] <= 0:
                raise UsageError(f"--set {key} must be a positive integer, got {value}.")
        else:
            known = ", ".join(list(EP.PARAM_NAMES) + [k for k in fields
                                                      if k not in NOT_SETTABLE])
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


def null_program(cfg: EP.EpisodeConfig):
    """RoomR's do-nothing baseline as a program of the episode program's signature."""
    lay = cfg.layout()

    def one(task):
        g = truth.metric_state(lay, task.fields, task.goal_qpos)
        s = truth.metric_state(lay, task.fields, task.start_qpos)
        m = mt.compute_metrics(g, s, s)
        return dict(m, start_energy=m["start_energy_total"], end_energy=m["end_energy_total"])

    return jax.jit(lambda params, tasks, enc, keys: jax.vmap(one)(tasks))


def episode_rows(arrays, rows, out) -> list[dict]:
    """Result rows of one batch: dataset columns plus the program's outputs."""
    res = []
    for j, e in enumerate(rows):
        r = {"episode_id": int(arrays["episode_id"][e]),
             "changes": int(arrays["moved"][e].sum() + arrays["open_changed"][e].sum()),
             "area": float(arrays["area"][arrays["scene_index"][e]])}
        for k in EPISODE_COLUMNS[3:]:
            r[k] = float(out[k][..., j]) if k in out else float("nan")
        res.append(r)
    return res


def summarize(rows: list[dict]) -> dict:
    """The RoomR means with 95% CIs and the walkthrough diagnostics of a set of rows."""
    metrics = {f"unshuffle/{k}": mean_ci([r[k] for r in rows], 0.0, METRIC_UPPER[k])
               for k in METRIC_KEYS}
    for k in ("coverage", "objects_seen_close", "steps_walkthrough"):
        metrics[f"walkthrough/{k}"] = mean_ci([r[k] for r in rows], None)
    metrics["match/matches"] = mean_ci([r["matches"] for r in rows], None)
    return metrics


def episode_config(agent: str, dataset: str, preset: str, static_over: dict) -> EP.EpisodeConfig:
    static = dict(PRESETS[(dataset, preset)], **static_over)
    cfg = EP.EpisodeConfig(agent=agent if agent != "null" else "cavr", family=dataset)
    try:
        return dataclasses.replace(cfg, **static)
    except (TypeError, ValueError) as err:
        raise UsageError(f"Bad episode setting: {err}.") from None


def check_agent(agent: str) -> None:
    if agent not in AGENTS:
        raise UsageError(f"Unknown agent '{agent}'; known: {', '.join(AGENTS)}.")


def program_for(agent: str, cfg: EP.EpisodeConfig):
    return null_program(cfg) if agent == "null" else EP.episode_program(cfg)


def prepare(args, command: str, extra: dict | None = None):
    """Checks the request, claims the run folder and loads data and encoder.

    Returns (cfg, params, arrays, n, enc_cfg, enc_params, mesh); `mesh` is the `rooms` mesh
    the batches are sharded over (`sharding.batch_mesh`, which checks --devices and --batch)."""
    from envs.dataset import check_request

    check_agent(args.agent)
    check_request(args.dataset, args.split, args.episodes)
    params_over, static_over = parse_sets(args.set)
    cfg = episode_config(args.agent, args.dataset, args.preset, static_over)
    mesh = sharding.batch_mesh(args.batch, args.devices)
    enc_cfg, enc_params = (None, None)
    if args.agent in ("cavr", "coverage", "category"):
        enc_cfg, enc_params = load_encoder_params(args.encoder)
    # the cheap checks above come before a dataset may be generated, and every check before
    # the folder is claimed: a mistyped option leaves no config.json behind that would
    # refuse the corrected command as a different run
    arrays, manifest = get_dataset(args.dataset, args.split, args.episodes, args.seed, args.data)
    if manifest["family"] != args.dataset:
        raise UsageError(f"--data '{args.data}' holds a {manifest['family']} dataset, not "
                         f"{args.dataset}.")
    cfg = cfg.for_dataset(arrays)
    config = {"command": command, "dataset": args.dataset, "split": args.split,
              "episodes": args.episodes, "seed": args.seed, "agent": args.agent,
              "data": args.data, "batch": args.batch, "encoder": args.encoder,
              "params": params_over, "episode_config": dataclasses.asdict(cfg),
              **(extra or {})}
    claim_run_folder(args.out, config)
    n = args.episodes or manifest["num_episodes"]
    if enc_params is None:
        cfg = dataclasses.replace(cfg, use_encoder=False)
    return cfg, make_params(params_over), arrays, n, enc_cfg, enc_params, mesh


def print_table(title: str, metrics: dict) -> None:
    print(title)
    for k in METRIC_KEYS:
        m = metrics[f"unshuffle/{k}"]
        ci = "" if m["ci95"] is None else f"  [{m['ci95'][0]:.3f}, {m['ci95'][1]:.3f}]"
        mean = float("nan") if m["mean"] is None else m["mean"]
        print(f"  {k:18s} {mean:.3f}{ci}")


def run(args) -> int:
    cfg, params, arrays, n, enc_cfg, enc_params, mesh = prepare(args, "eval")
    part_dir = os.path.join(args.out, "partial")
    program = sharding.on_mesh(program_for(args.agent, cfg), mesh)  # no collectives
    pidx, pcount = multihost.initialize_from_env()
    num_batches = len(batches_of(n, args.batch))
    timing = run_batches(program, params, arrays, n, args.batch, args.seed, enc_params,
                         part_dir, functools.partial(episode_rows, arrays),
                         desc=f"eval {args.agent}", place=sharding.placer(mesh),
                         batch_ids=multihost.host_batches(num_batches, pidx, pcount))
    if not multihost.should_assemble(part_dir, num_batches, pidx, pcount):
        return 0
    all_rows = sorted(collect_rows(part_dir), key=lambda r: r["episode_id"])
    write_csv_atomic(os.path.join(args.out, "episodes.csv"), all_rows, EPISODE_COLUMNS)
    metrics = summarize(all_rows)
    metrics["eval/episodes"] = len(all_rows)
    metrics["eval/episodes_per_s"] = (timing["episodes_run"] / timing["run_s"]
                                      if timing["run_s"] > 0 else None)
    metrics["eval/compile_s"] = timing["compile_s"]
    metrics["eval/device"] = str(jax.devices()[0].device_kind)
    metrics["eval/devices"] = int(mesh.devices.size)
    metrics["eval/encoder"] = None if enc_cfg is None else (args.encoder or "shipped default")
    write_json_atomic(os.path.join(args.out, "metrics.json"), metrics)
    print_table(f"{args.agent} agent on {args.dataset}/{args.split}, {len(all_rows)} episodes "
                f"-> {args.out}", metrics)
    return 0
