"""The episode program as five compiled stages (`cavr eval --compile split`).

`eval.episode.episode_program` is one XLA program: the walkthrough, the unshuffle
(closer-aligned retrace with the diff-cloud), the plan (DBSCAN, appearance features,
matching), the rearrangement (the executor) and the settling with the metrics. XLA compiles
one program on one thread. Here each stage is its own program (`vmap` over the rooms; the
same functions and keys as `run_episode`), fed the earlier stages' outputs, which stay on the
device, and the five are compiled at the same time. On one H100's 16-core host that took
23.5 s against the whole program's 56.4 s, cold, in one run; the run time is the whole
program's (session 23's H100: the stages' sum 1.6% under it); on two cores it does not pay
(docs/PERFORMANCE.md, "Compile"). `chain` is the one place that says which stage's outputs
feed which: `cavr eval`, the stage benchmark and the compile benchmark all run it.

With the program cache on (`eval.jobs.program_cache`), `SplitProgram.compile_cached` keeps
each stage's lowered form on disk as the whole program's is kept, so that a warm run neither
traces nor lowers: each stage is exported as a function of flat leaves whose outputs are
plain tuples and dicts (`plain`: `jax.export` serializes no custom pytree nodes), keyed by
the stage, the config and the episode's inputs (the stages' intermediate shapes follow from
those), and on a warm run the five exported programs are chained through their own output
shapes.
"""

from __future__ import annotations

import concurrent.futures
import functools
import time

import jax

from eval.jobs import program_cache as PC

STAGES = ("walkthrough", "unshuffle", "plan", "rearrange", "settle_metrics")
# each stage's vmap axes: the rooms' axis of its arguments (None: shared by the batch)
AXES = {"walkthrough": (None, 0, None, 0), "unshuffle": (None, 0, None, 0, 0),
        "plan": (None, 0, None, 0, 0), "rearrange": (None, 0, 0, 0, 0, 0),
        "settle_metrics": (None, 0, 0, 0, 0)}


def stage_functions(cfg):
    """{stage: one room's function}: the episode program's stages, each taking the earlier
    stages' outputs (the keys split as `run_episode` splits them) and returning, last, its
    part of `run_episode`'s output dict."""
    from cavr_jax import agent as AG
    from eval import episode as EP

    agent = cfg.make_agent()

    def walkthrough(params, task, models, key):
        key_walk, _ = jax.random.split(key)
        nk = EP.noise_keys(params, key)
        ws, ag, close, floor, _ = EP.walkthrough_stage(cfg, agent, params, task, key_walk, False,
                                                       nk.walk, AG.as_models(models))
        return ag, EP.walkthrough_report(params, task, ws.steps, close, floor)

    def unshuffle(params, task, models, key, ag):
        nk = EP.noise_keys(params, key)
        us, ag, drift, start, aligned = EP.unshuffle_stage(cfg, agent, params, task, ag, nk, key,
                                                           False, AG.as_models(models))
        return us, ag, drift, start, {"steps_unshuffle": us.steps, "aligned_frames": aligned.sum()}

    def plan(params, task, models, key, ag):
        _, key_label = jax.random.split(key)
        ag, planned = agent.plan(ag, params.agent(),
                                 EP.plan_inputs(cfg, params, task, AG.as_models(models), key_label))
        return ag, {k: v for k, v in planned.items() if k != "figures"}

    def rearrange(params, task, key, us, ag, drift):
        nk = EP.noise_keys(params, key)
        us, ag, _ = EP.rearrange_stage(cfg, agent, params, task, us, ag, drift, nk, key)
        return us, ag, {"steps_rearrange": us.steps}

    def settle_metrics(params, task, us, start, ag):
        return EP.final_report(agent, EP.settle_stage(cfg, task, us, start)[1], ag)

    return {"walkthrough": walkthrough, "unshuffle": unshuffle, "plan": plan,
            "rearrange": rearrange, "settle_metrics": settle_metrics}


def chain(call, params, tasks, models, keys) -> dict:
    """`run_episode`'s output dict from the five stages: `call(stage, *args)` runs one (a
    compiled program, a tracer's shapes, a recorder) and returns its outputs."""
    ag, walk = call("walkthrough", params, tasks, models, keys)
    us, ag, drift, start, unsh = call("unshuffle", params, tasks, models, keys, ag)
    ag, planned = call("plan", params, tasks, models, keys, ag)
    us, ag, rearr = call("rearrange", params, tasks, keys, us, ag, drift)
    final = call("settle_metrics", params, tasks, us, start, ag)
    return {**walk, **unsh, **planned, **rearr, **final}  # `run_episode`'s order: later keys win


def vmapped_stages(cfg) -> dict:
    """{stage: vmap(stage over the rooms)} for `cfg` (an `EpisodeConfig`)."""
    return {k: jax.vmap(f, in_axes=AXES[k]) for k, f in stage_functions(cfg).items()}


@functools.lru_cache(maxsize=None)
def stage_programs(cfg) -> dict:
    """{stage: jit(vmap(stage over the rooms))} for `cfg`."""
    return {k: jax.jit(f) for k, f in vmapped_stages(cfg).items()}


def lower_stages(cfg, inputs) -> tuple[dict, dict]:
    """The five stages traced and lowered one after the other, each from the earlier stages'
    output shapes (tracing holds Python's lock: nothing to overlap): ({stage: lowered},
    {stage: {trace_s, lower_s}})."""
    fns = stage_programs(cfg)
    lowered, per = {}, {}

    def call(name, *args):
        t0 = time.perf_counter()
        traced = fns[name].trace(*args)
        t1 = time.perf_counter()
        lowered[name] = traced.lower()
        per[name] = {"trace_s": t1 - t0, "lower_s": time.perf_counter() - t1}
        return traced.out_info

    chain(call, *inputs)
    return lowered, per


def compile_stages(lowered: dict, threads: int, per: dict | None = None) -> dict:
    """{stage: compiled}: XLA's compiles of `lower_stages`' programs, `threads` at a time
    (XLA releases Python's lock while it compiles); each one's seconds go to
    `per[stage]["compile_s"]`."""
    per = {} if per is None else per

    def one(name):
        t0 = time.perf_counter()
        out = lowered[name].compile()
        per.setdefault(name, {})["compile_s"] = time.perf_counter() - t0
        return out

    with concurrent.futures.ThreadPoolExecutor(max(1, threads)) as pool:
        return dict(zip(lowered, pool.map(one, list(lowered))))


class SplitProgram:
    """`episode_program(cfg)`'s signature and outputs, run as the five stage programs:
    `program(params, tasks, models, keys)` -> dict; `program.lower(*inputs).compile()`
    traces the stages one after the other and compiles them `threads` at a time (what
    `eval.jobs.runner` calls)."""

    def __init__(self, cfg, threads: int = len(STAGES)):
        self.cfg, self.threads = cfg, threads

    def __call__(self, *inputs):
        fns = stage_programs(self.cfg)
        return chain(lambda name, *args: fns[name](*args), *inputs)

    def lower(self, *inputs):
        return _Lowered(self.cfg, self.threads, inputs)

    def compile_cached(self, inputs: tuple):
        """`(compiled, how)` as `eval.jobs.program_cache.compile_cached` gives them: the five
        stages' exported forms loaded from the program cache ("loaded": nothing traced) or
        traced, lowered and kept there ("exported"), then compiled `threads` at a time; None
        (the ordinary `lower().compile()`) where the cache is off, the inputs span several
        devices or anything fails."""
        if not PC.cache_enabled() or not PC.single_device(jax.tree.leaves(inputs)):
            return self.lower(*inputs).compile(), None
        try:
            paths = {s: PC.program_path(("episode_stage", s, self.cfg), inputs) for s in STAGES}
        except PC.Uncacheable as err:
            PC.note(f"not kept: {err}")
            return self.lower(*inputs).compile(), None
        try:
            exported, how = PC.load_or_export(paths, lambda: export_stages(self.cfg, inputs))
        except Exception as err:  # noqa: BLE001 - not exportable: the ordinary way
            PC.note(f"stages not exported: {type(err).__name__}: {str(err)[:300]}")
            return self.lower(*inputs).compile(), None
        try:
            t0 = time.perf_counter()
            lowered = lower_exported(exported, inputs)
            t1 = time.perf_counter()
            compiled = compile_stages(lowered, self.threads)
            PC.note(f"stages {how}: lowered in {t1 - t0:.1f} s, compiled in "
                    f"{time.perf_counter() - t1:.1f} s ({self.threads} at a time)")
        except Exception as err:  # noqa: BLE001 - whatever went wrong: the ordinary way
            PC.note(f"the exported stages did not compile: {type(err).__name__}: {str(err)[:300]}")
            for p in paths.values():
                p.unlink(missing_ok=True)
            return self.lower(*inputs).compile(), None
        return (lambda *xs: chain(lambda name, *args: compiled[name](*jax.tree.leaves(args)),
                                  *xs)), how


def plain(tree):
    """`tree` with every node other than a dict, a plain tuple or list and None replaced by
    the tuple of its leaves: the same leaves in the same order, in a structure `jax.export`
    can serialize."""
    if isinstance(tree, dict):
        return {k: plain(v) for k, v in tree.items()}
    if type(tree) in (tuple, list):
        return type(tree)(plain(v) for v in tree)
    if tree is None or jax.tree.structure(tree).num_nodes == 1:
        return tree
    return tuple(jax.tree.leaves(tree))


def _shapes(avals) -> list:
    return [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]


def export_stages(cfg, inputs) -> dict:
    """{stage: jax.export.Exported}: each stage (vmapped over the rooms) exported as a function
    of its arguments' flat leaves returning `plain` outputs, one after the other, each from the
    earlier stages' output shapes."""
    fns = vmapped_stages(cfg)
    exported = {}

    def call(name, *args):
        leaves, treedef = jax.tree.flatten(args)
        out_tree = []

        def flat(*xs):
            out = fns[name](*jax.tree.unflatten(treedef, xs))
            out_tree.append(jax.tree.structure(out))
            return plain(out)

        t0 = time.perf_counter()
        exported[name] = PC.export_flat(flat, leaves)
        PC.note(f"stage {name} exported in {time.perf_counter() - t0:.1f} s")
        return jax.tree.unflatten(out_tree[0], _shapes(exported[name].out_avals))

    chain(call, *inputs)
    return exported


def lower_exported(exported: dict, inputs) -> dict:
    """{stage: lowered}: the exported stages lowered (no tracing of the agent or the
    simulator), each from the earlier ones' output shapes."""
    lowered = {}

    def call(name, *args):
        e = exported[name]
        lowered[name] = jax.jit(e.call).lower(*jax.tree.leaves(args))
        return jax.tree.unflatten(e.out_tree, _shapes(e.out_avals))

    chain(call, *inputs)
    return lowered


class _Lowered:
    def __init__(self, cfg, threads, inputs):
        self.lowered, self.per = lower_stages(cfg, inputs)
        self.threads = threads

    def compile(self):
        compiled = compile_stages(self.lowered, self.threads, self.per)
        return lambda *inputs: chain(lambda name, *args: compiled[name](*args), *inputs)
