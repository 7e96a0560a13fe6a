"""`cavr bench stages`: where the episode program's time goes, stage by stage.

    cavr bench stages [--episodes N] [--batch B] [--preset quick|full|paper] [--level ...]
                      [--agent A] [--set k=v ...] [--reps R] [--skip-whole] [--json F]

The episode program (`eval.episode.run_episode`) is five stages run one after the other in one
compiled program: the walkthrough, the unshuffle (closer-aligned retrace with the diff-cloud),
the plan (DBSCAN, appearance features, matching), the rearrangement (the executor) and the
settling with the metrics. Here each stage is its own compiled program (`eval.chained`, what
`cavr eval --compile split` runs: `vmap` over the batch's rooms, the same functions and keys
as the episode), fed the earlier stages' outputs, and timed apart: one untimed pass makes
every stage's inputs, then R repetitions time each stage over all batches (median). Beside the three stepping stages runs the environment alone
for the same number of steps (render + step with a fixed cycle of actions, no agent) and the
render alone (the stage's state turned each step, so nothing can be hoisted): a stage's time
minus its environment's is the agent's share. The whole episode program is timed in the same
run (unless `--skip-whole`), so the record shows what splitting it costs (the stages' sum
against the whole), and the split's metrics are checked against the whole program's
(`max_metric_difference`); `episode_metrics` holds each episode's metrics from the stages.
"""

from __future__ import annotations

import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval.chained import STAGES, chain, compile_stages, lower_stages


def environment_functions(cfg):
    """{name: (one room's function of (task, key, stage), stage)} of the environment alone:
    `env_<stage>` renders and steps for the stage's number of steps (actions cycling through
    move ahead, rotate left and right; interactions as the stage has them), `render` renders
    the walkthrough's number of frames, turning between frames. The stage is a traced
    argument, so loops of the same length and interactions are one function (the walkthrough's
    and the unshuffle's, when their budgets match: one compiled program for both)."""
    from envs import env as E
    from envs.batching import per_room

    ecfg = cfg.env()
    zero3 = jnp.zeros(3, jnp.float32)

    loops = {}

    def env_loop(stage, steps, interactions):
        def fn(task, key, stage):
            def body(s, t):
                s = E.observed(ecfg, s)
                return E.step(ecfg, s, t % 3, zero3, interactions=interactions,
                              observe_now=False), s.obs.depth[0, 0]
            s0 = per_room(E.reset(ecfg, task, stage, observe_now=False), key)
            return jax.lax.scan(body, s0, jnp.arange(steps))[1]
        return loops.setdefault((steps, interactions), fn), stage

    def render(task, key, stage):
        def body(s, t):
            s = s.replace(heading=(s.heading + 1) % 4)
            return s, E.observed(ecfg, s).obs.depth[0, 0]
        s0 = per_room(E.reset(ecfg, task, stage, observe_now=False), key)
        return jax.lax.scan(body, s0, jnp.arange(cfg.walk_steps + 1))[1]

    return {"env_walkthrough": env_loop(E.WALKTHROUGH, cfg.walk_steps + 1, False),
            "env_unshuffle": env_loop(E.UNSHUFFLE, cfg.unshuffle_steps + 1, False),
            "env_rearrange": env_loop(E.UNSHUFFLE, cfg.rearrange_steps, True),
            "render": (render, E.WALKTHROUGH)}


def _timed(fn, args_per_batch, reps: int) -> tuple[float, list[float], list]:
    """(compile seconds, repetition seconds, outputs of the first pass) of the jitted `fn`
    over every batch's arguments."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args_per_batch[0]).compile()
    compile_s = time.perf_counter() - t0
    outs = [jax.block_until_ready(compiled(*a)) for a in args_per_batch]
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready([compiled(*a) for a in args_per_batch])
        times.append(time.perf_counter() - t0)
    return compile_s, times, outs


def bench_stages(a) -> dict:
    from eval import episode as EP
    from eval.bench.episode import setup

    from eval.errors import UsageError

    if EP.never_acts(a.agent):
        raise UsageError(f"--agent {a.agent} never acts: its episode has no stages to time.")
    cfg, params, params_over, models, host = setup(a)
    dev = jax.devices()[0]
    rec = {"bench": "stages", "device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__,
           "episodes": a.episodes, "batch": a.batch, "agent": a.agent, "preset": a.preset,
           "level": a.level, "resolution": cfg.resolution, "params": params_over, "reps": a.reps,
           "steps": {"walkthrough": cfg.walk_steps + 1, "unshuffle": cfg.unshuffle_steps + 1,
                     "rearrange": cfg.rearrange_steps, "settle": cfg.settle_steps},
           "stages": {}, "environment": {}}
    from eval.scale import sharding

    # the inputs on one device as `cavr eval` places them, and the stages compiled the way
    # `cavr eval --compile split` compiles them (one at a time here): the same programs
    place = sharding.placer(sharding.rooms_mesh(1))
    placed = [place((params, b[1], models, b[2])) for b in host]
    params, models = placed[0][0], placed[0][2]
    tasks = [p[1] for p in placed]
    keys = [p[3] for p in placed]
    n = len(host)
    lowered, per = lower_stages(cfg, (params, tasks[0], models, keys[0]))
    compiled = compile_stages(lowered, 1, per)
    runs = {k: {"compile_s": sum(per[k].values())} for k in STAGES}
    args = {k: [] for k in STAGES}

    def first_pass(name, *a_):  # runs each stage, keeps its inputs for the timed passes
        args[name].append(a_)
        return jax.block_until_ready(compiled[name](*a_))

    metrics = [chain(first_pass, params, tasks[i], models, keys[i]) for i in range(n)]
    for name in STAGES:  # each stage over every batch, R times
        times = []
        for _ in range(a.reps):
            t0 = time.perf_counter()
            jax.block_until_ready([compiled[name](*x) for x in args[name]])
            times.append(time.perf_counter() - t0)
        runs[name].update(median_s=statistics.median(times), times_s=times)
    total = sum(r["median_s"] for r in runs.values())
    for name in STAGES:
        r = runs[name]
        r.update(share=r["median_s"] / total,
                 ms_per_episode=1000.0 * r["median_s"] / a.episodes)
        rec["stages"][name] = r
    programs = {}  # one jitted program per function: the same loop for two stages compiles once
    for name, (f, stage_id) in environment_functions(cfg).items():
        prog = programs.setdefault(f, jax.jit(jax.vmap(f, in_axes=(0, 0, None))))
        c, times, _ = _timed(prog, [(tasks[i], keys[i], jnp.int32(stage_id)) for i in range(n)],
                             a.reps)
        med = statistics.median(times)
        rec["environment"][name] = {"compile_s": c, "median_s": med, "times_s": times,
                                    "ms_per_episode": 1000.0 * med / a.episodes}
    for name in ("walkthrough", "unshuffle", "rearrange"):
        env_s = rec["environment"]["env_" + name]["median_s"]
        rec["stages"][name]["environment_share"] = min(env_s / runs[name]["median_s"], 1.0)
    keys4 = ("success", "fixed_strict", "energy_remaining", "misplaced")
    # each episode's metrics as the chained stages give them (padding rows dropped)
    rec["episode_metrics"] = {k: [float(v) for b, m in zip(host, metrics)
                                  for v in np.asarray(m[k])[:b[0]]] for k in keys4}
    rec["stages_sum_s"] = total
    if not a.skip_whole:
        c, times, whole_out = _timed(EP.episode_program(cfg),
                                     [(params, tasks[i], models, keys[i]) for i in range(n)],
                                     a.reps)
        whole = statistics.median(times)
        rec["whole"] = {"compile_s": c, "median_s": whole, "times_s": times,
                        "episodes_per_s": a.episodes / whole}
        # the split computes the same episodes: its metrics against the whole program's
        rec["max_metric_difference"] = {
            k: max(float(np.max(np.abs(np.asarray(m[k], np.float64)
                                       - np.asarray(w[k], np.float64))))
                   for m, w in zip(metrics, whole_out)) for k in keys4}
        rec["split_overhead"] = total / whole - 1.0
    rec["largest"] = max(STAGES, key=lambda k: runs[k]["median_s"])
    return rec


def run(a) -> int:
    """`cavr bench stages` from parsed arguments (`eval.cli.bench_args`): prints a table and
    the record and, with `--json`, writes it."""
    from eval.jobs.files import write_json_atomic

    rec = bench_stages(a)
    for name, r in rec["stages"].items():
        env = r.get("environment_share")
        print(f"  {name:15s} {r['median_s']:9.3f} s  {100 * r['share']:5.1f}%"
              + ("" if env is None else f"  (environment {100 * env:.0f}%)"))
    if "whole" in rec:
        print(f"  whole program   {rec['whole']['median_s']:9.3f} s  "
              f"({rec['whole']['episodes_per_s']:.2f} episodes/s; stages' sum "
              f"{100 * rec['split_overhead']:+.0f}%)")
    print(json.dumps(rec))
    if a.json:
        write_json_atomic(a.json, rec)
    return 0
