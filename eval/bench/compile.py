"""`cavr bench compile`: where the episode program's compile time goes.

Times the three stages of `jax.jit` apart on the program `cavr eval` runs (the same
configuration, dataset rows and encoder): tracing to a jaxpr, lowering to StableHLO, and
XLA's compile. It also counts the program's jaxpr equations by the source function that
made them (nested scans and conds included), the measure that guided the cuts listed in
the README's performance section. With the compile cache on (the default), a program
compiled before on this machine loads from disk; `CAVR_JIT_CACHE=0` measures a cold compile.
With `--stages-threads N` the same run also compiles the episode's five stages as separate
programs (`eval.chained`, what `cavr eval --compile split` runs), N of XLA's compiles at a
time, and records how long that takes against the whole program: what splitting the program
saves on a machine with several cores.
"""

from __future__ import annotations

import collections
import json
import os
import time

import jax

from eval.bench.episode import setup

HERE = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo


def _where(eqn) -> tuple[str, str]:
    """(file relative to the project or 'library:...', function) that made `eqn`."""
    from jax._src import source_info_util

    frame = source_info_util.user_frame(eqn.source_info.traceback)
    if frame is None:
        return "(made by JAX's transformations)", ""
    name = frame.file_name
    if name.startswith(HERE + os.sep):
        name = os.path.relpath(name, HERE)
    elif "site-packages" in name:
        name = "library:" + name.split("site-packages" + os.sep)[-1]
    return name, frame.function_name


def equations_by_function(closed_jaxpr) -> collections.Counter:
    """Counter of (file, function) -> jaxpr equations, sub-jaxprs included."""
    from jax.extend import core as jcore

    counts: collections.Counter = collections.Counter()
    stack = [closed_jaxpr.jaxpr]
    while stack:
        jaxpr = stack.pop()
        for eqn in jaxpr.eqns:
            counts[_where(eqn)] += 1
            for p in eqn.params.values():
                for sub in p if isinstance(p, (tuple, list)) else (p,):
                    if isinstance(sub, jcore.ClosedJaxpr):
                        stack.append(sub.jaxpr)
                    elif isinstance(sub, jcore.Jaxpr):
                        stack.append(sub)
    return counts


def split_compile(cfg, params, models, tasks, keys, threads: int) -> dict:
    """The episode's five stages (`eval.chained`, each `vmap`ped over the rooms) traced and
    lowered one after the other, each from the earlier stages' output shapes, then
    XLA-compiled `threads` at a time: {trace_lower_s, compile_wall_s, total_s, stages: {name:
    {trace_s, lower_s, compile_s}}}. Tracing holds Python's lock, so only XLA's compiles
    overlap."""
    from eval.chained import compile_stages, lower_stages

    t0 = time.perf_counter()
    lowered, per = lower_stages(cfg, (params, tasks, models, keys))
    t1 = time.perf_counter()
    compile_stages(lowered, threads, per)
    t2 = time.perf_counter()
    return {"threads": threads, "trace_lower_s": t1 - t0, "compile_wall_s": t2 - t1,
            "total_s": t2 - t0, "stages": per}


def bench_compile(a) -> dict:
    from eval import episode as EP

    a.episodes, a.reps = a.batch, 1  # setup's inputs: one batch, the program's shape
    cfg, params, params_over, enc, host = setup(a)
    _, tasks, keys = host[0]
    prog = EP.episode_program(cfg)
    t0 = time.perf_counter()
    traced = prog.trace(params, tasks, enc, keys)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    counts = equations_by_function(traced.jaxpr)
    total = sum(counts.values())
    dev = jax.devices()[0]
    return {"bench": "compile", "device": f"{dev.platform}:{dev.device_kind}",
            "jax": jax.__version__, "batch": a.batch, "agent": a.agent, "preset": a.preset,
            "params": params_over, "resolution": cfg.resolution,
            "compile_cache": bool(jax.config.jax_compilation_cache_dir),
            "trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2,
            "total_s": t3 - t0, "jaxpr_equations": total,
            "stablehlo_lines": lowered.as_text().count("\n"),
            "top_functions": [{"file": f, "function": fn, "equations": n,
                               "share": n / total}
                              for (f, fn), n in counts.most_common(a.top)],
            **split_record(a, cfg, params, enc, tasks, keys, t3 - t0)}


def split_record(a, cfg, params, enc, tasks, keys, whole_s) -> dict:
    """`--stages-threads N`: {"split": split_compile's record, with the whole program's
    seconds over the split's as `speedup`} (nothing without the option)."""
    if not a.stages_threads:
        return {}
    rec = split_compile(cfg, params, enc, tasks, keys, a.stages_threads)
    rec["speedup"] = whole_s / rec["total_s"]
    return {"split": rec}


def run(a) -> int:
    """`cavr bench compile` from parsed arguments (`eval.cli.bench_args`): prints the record
    and, with `--json`, writes it."""
    from eval.jobs.files import write_json_atomic

    rec = bench_compile(a)
    print(json.dumps(rec))
    if a.json:
        write_json_atomic(a.json, rec)
    return 0
