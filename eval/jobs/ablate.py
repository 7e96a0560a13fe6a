"""`cavr ablate`: the paper's Table 3 on the same episodes.

Exploration {closer-aligned-retrace (`cavr`), coverage, semantic search} (`--exploration`,
all three by default) x matching weights {uniform, visual, geometric, both}. The weight mode is a traced parameter (`match_weights`), so each exploration
policy is one compiled program vmapped over the four modes (`eval.jobs.sweep`). Writes
`episodes.csv` (one row per exploration, weights and episode), `ablation.csv`, `ablation.md`
(a Markdown table of means with 95% confidence intervals) and `metrics.json`. Resumable.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax

from eval import episode as EP
from eval import results as R
from eval.jobs import evaluate as EV
from eval.scale import sharding
from eval.jobs import sweep as SW
from eval.errors import UsageError
from eval.jobs.files import write_bytes_atomic, write_json_atomic
from eval.jobs.program_cache import own_program_id
from eval.jobs.runner import collect_rows, run_batches, write_csv_atomic

EXPLORATION = {"cavr": "closer-aligned-retrace", "coverage": "coverage", "semantic": "semantic"}
WEIGHTS = tuple(range(len(EP.MATCH_MODES)))


def _fmt(m: dict, digits: int = 3) -> str:
    if m["mean"] is None:
        return "n/a"
    lo, hi = m["ci95"]
    return f"{m['mean']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def markdown(table: list[dict], n: int) -> str:
    head = ("| exploration | matching weights | Success | Fixed Strict | Energy Remaining | "
            "Misplaced |\n|---|---|---|---|---|---|\n")
    body = "".join(f"| {r['exploration']} | {r['matching']} | "
                   + " | ".join(_fmt(r["metrics"][f"unshuffle/{k}"]) for k in R.TABLE_KEYS)
                   + " |\n" for r in table)
    return (head + body + f"\n{n} episodes per row, the same episodes in every row; "
            "mean [95% confidence interval].\n")


def run(args) -> int:
    if any(s.split("=", 1)[0] == "match_weights" for s in args.set):
        raise UsageError("--set match_weights conflicts with the ablation, which runs every "
                         "matching-weight mode.")
    rows_of = [e.strip() for e in args.exploration.split(",") if e.strip()]
    bad = [e for e in rows_of if e not in EXPLORATION]
    if bad or not rows_of or len(set(rows_of)) != len(rows_of):
        raise UsageError(f"--exploration must be distinct names among {', '.join(EXPLORATION)}, "
                         f"got '{args.exploration}'.")
    # the semantic row's network is loaded with the others (prepare), before anything runs
    args.agent = "semantic" if "semantic" in rows_of else "cavr"
    cfg, params, arrays, n, enc_cfg, models, mesh = EV.prepare(
        args, "ablate", extra={"exploration": rows_of, "matching": EP.MATCH_MODES})
    pv = EP.sweep_points(params, "match_weights", list(WEIGHTS))
    part_dir = os.path.join(args.out, "partial")
    timings = {}
    for agent in rows_of:
        acfg = dataclasses.replace(cfg, agent=agent)
        rows_fn = functools.partial(SW.sweep_rows, arrays, "match_weights", list(WEIGHTS))

        def tagged(rows, out, agent=agent, rows_fn=rows_fn):
            return [dict(r, exploration=agent) for r in rows_fn(rows, out)]

        prog = SW.packed_sweep_program(acfg, mesh)
        timings[agent] = run_batches(prog, pv, arrays, n, args.batch, args.seed, models,
                                     part_dir, tagged, desc=f"ablate {EXPLORATION[agent]}",
                                     name=agent, place=sharding.placer(mesh),
                                     program_id=own_program_id(prog, EP.sweep_program, acfg))
    rows, table = [], []
    for agent in rows_of:
        mine = collect_rows(part_dir, name=agent)
        rows += sorted(mine, key=lambda r: (r["match_weights"], r["episode_id"]))
        for w in WEIGHTS:
            sel = [r for r in mine if r["match_weights"] == w]
            table.append({"exploration": EXPLORATION[agent], "matching": EP.MATCH_MODES[w],
                          "metrics": R.summarize(sel)})
    for r in rows:
        r["match_weights"] = EP.MATCH_MODES[r["match_weights"]]
    write_csv_atomic(os.path.join(args.out, "episodes.csv"), rows,
                     ("exploration", "match_weights") + R.COLUMNS)
    flat = [{"exploration": t["exploration"], "matching": t["matching"],
             **{f"{k}_{s}": v for k in R.TABLE_KEYS
                for s, v in zip(("mean", "ci95_low", "ci95_high"),
                                [t["metrics"][f"unshuffle/{k}"]["mean"]]
                                + list(t["metrics"][f"unshuffle/{k}"]["ci95"] or (None, None)))}}
            for t in table]
    write_csv_atomic(os.path.join(args.out, "ablation.csv"), flat, list(flat[0]))
    md = markdown(table, n)
    write_bytes_atomic(os.path.join(args.out, "ablation.md"), md.encode())
    run_s = sum(t["run_s"] for t in timings.values())
    ran = sum(t["episodes_run"] for t in timings.values()) * len(WEIGHTS)
    write_json_atomic(os.path.join(args.out, "metrics.json"), {
        "ablation": table, "eval/episodes": n,
        "eval/compile_s": sum(t["compile_s"] for t in timings.values()),
        "eval/value_episodes_per_s": ran / run_s if run_s > 0 else None,
        "eval/device": str(jax.devices()[0].device_kind), "eval/devices": int(mesh.devices.size)})
    print(f"ablation on {args.dataset}/{args.split}, {n} episodes -> {args.out}\n")
    print(md)
    return 0
