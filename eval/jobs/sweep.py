"""`cavr sweep`: one traced agent parameter over several values, as one vectorised program.

The episode program is vmapped over the values and over the rooms of a batch
(`eval.episode.sweep_program`), so a sweep of V values costs one compile, not V runs, and
a sweep of another parameter with as many values is the same program (every parameter is
traced: the compile cache serves it). Writes
`sweep_episodes.csv` (one row per value and episode), `sweep.csv` (per value: means with 68% and
95% confidence intervals), `metrics.json` and `sweep.png` (each metric against the value with a
68% band, like Fig. 4 of the CAVR paper). Resumable like `cavr eval`.
"""

from __future__ import annotations

import functools
import io
import os

import jax
import numpy as np

from eval import episode as EP
from eval import config as C
from eval import results as R
from eval.jobs import evaluate as EV
from eval.scale import sharding
from eval.errors import UsageError
from eval.jobs.files import write_bytes_atomic, write_json_atomic
from eval.jobs.program_cache import own_program_id
from eval.jobs.runner import collect_rows, run_batches, write_csv_atomic

SWEEP_METRICS = R.TABLE_KEYS + ("objects_seen_close", "coverage")
LABELS = {"success": "Success", "fixed_strict": "Fixed Strict",
          "energy_remaining": "Energy Remaining", "misplaced": "Misplaced",
          "objects_seen_close": "objects seen within epsilon_d", "coverage": "floor coverage"}
Z68 = 0.9945  # two-sided 68% normal quantile


def parse_values(param: str, text: str) -> list:
    if param not in EP.PARAM_NAMES:
        raise UsageError(f"Unknown parameter '{param}'; sweepable: {', '.join(EP.PARAM_NAMES)}.")
    items = [t for t in text.split(",") if t.strip()]
    if not items:
        raise UsageError(f"--values needs a comma-separated list of values, got '{text}'.")
    values = [C.parse_param_value(param, t, "--values") for t in items]
    if len(set(values)) != len(values):
        raise UsageError(f"--values lists a value twice: '{text}'.")
    return values


def value_label(param: str, v) -> str:
    return EP.MATCH_MODES[int(v)] if param == "match_weights" else f"{v:g}"


@functools.lru_cache(maxsize=None)
def packed_sweep_program(cfg: EP.EpisodeConfig, mesh=None):
    """The sweep program (the episode program's signature: (points, tasks, enc, keys) ->
    dict of (V, B), `EP.sweep_points`). On a `mesh` of several devices each device runs its
    own rooms for every value (`sharding.per_device`: no collectives)."""
    return sharding.on_mesh(EP.sweep_program(cfg), mesh, packed=True)


def sweep_rows(arrays, param, values, rows, out) -> list[dict]:
    res = []
    for i, v in enumerate(values):
        for r in R.episode_rows(arrays, rows, {k: a[i] for k, a in out.items()}):
            res.append(dict(r, **{param: v}))
    return res


def summary_rows(param: str, values, rows: list[dict]) -> list[dict]:
    out = []
    for v in values:
        sel = [r for r in rows if r[param] == v]
        row = {param: value_label(param, v), "episodes": len(sel)}
        for k in SWEEP_METRICS:
            lo, hi = R.BY_NAME[k].bounds
            m68 = R.mean_ci([r[k] for r in sel], lo, hi, z=Z68, key="ci68")
            m95 = R.mean_ci([r[k] for r in sel], lo, hi)
            row[k] = m68["mean"]
            row[f"{k}_ci68_low"], row[f"{k}_ci68_high"] = m68["ci68"] or (None, None)
            row[f"{k}_ci95_low"], row[f"{k}_ci95_high"] = m95["ci95"] or (None, None)
        out.append(row)
    return out


def plot(param: str, values, summary: list[dict], path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cats = param == "match_weights"
    x = np.arange(len(values)) if cats else np.asarray(values, float)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5))
    def column(name):
        return np.array([np.nan if r[name] is None else r[name] for r in summary], float)

    for ax, k in zip(axes.ravel(), SWEEP_METRICS):
        y, lo, hi = column(k), column(f"{k}_ci68_low"), column(f"{k}_ci68_high")
        ax.fill_between(x, lo, hi, alpha=0.25, label="68% CI")
        ax.plot(x, y, "o-")
        ax.set_title(LABELS[k])
        ax.set_xlabel(param)
        if cats:
            ax.set_xticks(x, [value_label(param, v) for v in values])
        ax.grid(alpha=0.3)
    axes[0, 0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, dpi=110, format="png")
    plt.close(fig)
    write_bytes_atomic(path, png.getvalue())


def run(args) -> int:
    if args.agent == "null":
        raise UsageError("The null agent has no parameters to sweep; choose cavr, coverage, "
                         "category or oracle.")
    values = parse_values(args.param, args.values)
    if any(s.split("=", 1)[0] == args.param for s in args.set):
        raise UsageError(f"--set {args.param} conflicts with --param {args.param}; give it in "
                         "--values only.")
    cfg, params, arrays, n, enc_cfg, models, mesh = EV.prepare(
        args, "sweep", extra={"param": args.param, "values": values})
    pv = EP.sweep_points(params, args.param, values)
    part_dir = os.path.join(args.out, "partial")
    program = packed_sweep_program(cfg, mesh)
    timing = run_batches(program, pv, arrays, n,
                         args.batch, args.seed, models, part_dir,
                         functools.partial(sweep_rows, arrays, args.param, values),
                         desc=f"sweep {args.param} x{len(values)}", place=sharding.placer(mesh),
                         program_id=own_program_id(program, EP.sweep_program, cfg))
    rows = sorted(collect_rows(part_dir), key=lambda r: (values.index(r[args.param]),
                                                         r["episode_id"]))
    write_csv_atomic(os.path.join(args.out, "sweep_episodes.csv"), rows,
                     (args.param,) + R.COLUMNS)
    summary = summary_rows(args.param, values, rows)
    cols = [args.param, "episodes"] + [c for k in SWEEP_METRICS for c in
                                       (k, f"{k}_ci68_low", f"{k}_ci68_high", f"{k}_ci95_low",
                                        f"{k}_ci95_high")]
    write_csv_atomic(os.path.join(args.out, "sweep.csv"), summary, cols)
    metrics = {"sweep/param": args.param, "sweep/values": values,
               "sweep/by_value": {value_label(args.param, v): R.summarize(
                   [r for r in rows if r[args.param] == v]) for v in values},
               "eval/episodes": n, "eval/value_episodes": len(rows),
               "eval/value_episodes_per_s": (timing["episodes_run"] * len(values) / timing["run_s"]
                                             if timing["run_s"] > 0 else None),
               "eval/compile_s": timing["compile_s"],
               "eval/device": str(jax.devices()[0].device_kind),
               "eval/devices": int(mesh.devices.size)}
    write_json_atomic(os.path.join(args.out, "metrics.json"), metrics)
    plot(args.param, values, summary, os.path.join(args.out, "sweep.png"),
         f"{args.agent} on {args.dataset}/{args.split}, {n} episodes per value")
    print(f"sweep of {args.param} ({args.agent}, {args.dataset}/{args.split}, {n} episodes per "
          f"value) -> {args.out}")
    print(f"  {args.param:>12s} " + " ".join(f"{k[:16]:>16s}" for k in R.TABLE_KEYS))
    for r in summary:
        print(f"  {r[args.param]:>12s} " + " ".join(
            f"{(float('nan') if r[k] is None else r[k]):16.3f}" for k in R.TABLE_KEYS))
    return 0
