"""`cavr bench render` and `cavr bench step`: benchmarks that print and write JSON (never tests).

Their arguments are in `eval.cli.bench_args`, with the other benchmarks': `cavr bench
episode|sweep ...` time the compiled episode and sweep programs per device count
(`eval.bench.episode`); `cavr bench compile ...` times the episode program's trace, lowering
and compile apart and counts its equations by source function (`eval.bench.compile`); `cavr
bench matching` and `cavr bench encoder` are in `eval.bench.matching` and
`train.bench_encoder`.

`cavr bench render --batch B --resolution R [--json PATH]` renders the `roomr` template (a
generated scene, rooms differing in configuration and camera pose) with the fused fast path
and with the vmapped `mjx.ray` reference in the same run, and reports frames/s and the ratio.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from envs import dataset as ds
from eval.jobs.files import write_json_atomic
from envs import template as tp
from eval.bench import render as bench_render


def roomr_scene(batch: int, seed: int = 0) -> bench_render.BenchScene:
    """A generated roomr scene; rooms differ in their shuffled state and camera pose."""
    arrays, _ = ds.generate("roomr", "val", episodes=8, seed=seed, workers=1)
    f = ds.episode_fields(arrays, 0)
    model = __import__("mujoco").MjModel.from_xml_string(tp.template_xml("roomr", f))
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(arrays["start_qpos"]), batch)
    qpos = arrays["start_qpos"][rows].astype(np.float64)
    starts = arrays["agent_start"][rows]
    poses = np.stack([0.25 * starts[:, 0], 0.25 * starts[:, 1], np.full(batch, 1.5),
                      rng.integers(0, 4, batch) * (np.pi / 2),
                      rng.integers(-2, 2, batch) * (np.pi / 6)], 1).astype(np.float32)
    from envs.observe import render_capacity, shown_geoms

    return bench_render.BenchScene(model, qpos, poses, geom_size=f["geom_size"][None].repeat(
        batch, 0).astype(np.float32), texture=f["geom_texture"].astype(np.float32),
        active=shown_geoms("roomr", f["geom_rgba"], np),
        capacity=render_capacity("roomr", f["geom_rgba"][None]))


def run(a) -> int:
    """`cavr bench render` and `cavr bench step` (`a.what`) from parsed arguments
    (`eval.cli.bench_args`): prints the record and, with `--json`, writes it."""
    if a.what == "step":
        rec = bench_step(a.batch, a.resolution, a.reps, a.skip_ref, a.parts)
    else:
        try:
            chunks = tuple(bench_render.parse_variant(c) for c in a.chunks.split(","))
        except ValueError:
            from eval.errors import UsageError

            raise UsageError("--chunks takes positive integers, none, "
                             f"{', '.join(bench_render.PALLAS_VARIANTS)}; "
                             f"got '{a.chunks}'.") from None
        if a.phases:
            rec = bench_render.phases(a.batch, a.resolution, chunks[0], a.reps,
                                      scene_fn=roomr_scene)
        else:
            rec = bench_render.run(a.batch, a.resolution, a.reps, chunks, scene_fn=roomr_scene,
                                   skip_ref=a.skip_ref)
    rec["scene"] = "roomr template (generated val scenes)"
    print(json.dumps(rec))
    if a.json:
        write_json_atomic(a.json, rec)
    return 0


def bench_step(batch: int, resolution: int, reps: int, skip_ref: bool,
               parts: bool = False) -> dict:
    """Room-steps/s of the env step (render included), fast path and reference."""
    import jax
    import jax.numpy as jnp

    from envs import actions as A
    from envs import env as E
    from envs.camera import CameraConfig

    arrays, _ = ds.generate("roomr", "val", episodes=8, seed=0, workers=1)
    rows = np.arange(batch) % len(arrays["episode_id"])
    tasks = E.tasks_from_dataset(arrays, rows)
    rng = np.random.default_rng(0)
    acts = jnp.asarray(rng.choice([A.MOVE_AHEAD, A.ROTATE_LEFT, A.ROTATE_RIGHT, A.LOOK_DOWN,
                                   A.LOOK_UP], batch), jnp.int32)
    pts = jnp.zeros((batch, 3), jnp.float32)
    from envs.observe import render_capacity

    cap = render_capacity("roomr", arrays["geom_rgba"])
    dev = jax.devices()[0]
    rec = {"device": f"{dev.platform}:{dev.device_kind}", "batch": batch,
           "resolution": resolution, "reps": reps, "jax": jax.__version__,
           "render_capacity": list(cap)}
    # ray_chunk, render_kernel: see EnvConfig
    variants = {"fast": {}, "fast_scan_rays": {"ray_chunk": 1},
                "fast_pallas": {"render_kernel": "pallas"},
                "fast_pallas_shade": {"render_kernel": "pallas-shade"}}
    if not skip_ref:
        variants["ref"] = {}
    for name, extra in variants.items():
        renderer = "ref" if name == "ref" else "fast"
        cfg = E.EnvConfig("roomr", CameraConfig(resolution=resolution), renderer=renderer,
                          render_capacity=cap if renderer == "fast" else None, **extra)
        _progress(f"{name}: {extra or 'the default step'} ...")
        reset, step = E.batched(cfg)
        s = reset(tasks, jnp.ones(batch, jnp.int32))
        if name == "fast":
            default = cfg, s  # the default step, for --parts
        first, med = bench_render.timed(step, (s, acts, pts), reps)
        rec[name] = {"room_steps_per_s": batch / med, "median_s": med, "first_s": first}
        _progress(f"{name}: {batch / med:,.0f} room-steps/s (compile and first run {first:.1f} s)")
    if "ref" in rec:
        rec["ratio"] = rec["fast"]["room_steps_per_s"] / rec["ref"]["room_steps_per_s"]
    if parts:
        rec["parts"] = _step_parts(*default, acts, pts, reps)
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    rec["peak_bytes"] = None if not stats else stats.get("peak_bytes_in_use")
    return rec


def _step_parts(cfg, state, acts, pts, reps: int) -> dict:
    """Median seconds of the parts of the step `cfg` for the batch `state` (observed):
    `render_s` (the observation alone, `env.observed`: kinematics and the frame search;
    `cavr bench render` times the other frame searches), `no_render_s` (the step with
    `observe_now=False`: navigation, interactions with their visibility and drop rays,
    bookkeeping) and `nav_no_render_s` (the same with `interactions=False`)."""
    import functools

    import jax

    from envs import env as E

    render = jax.jit(jax.vmap(functools.partial(E.observed, cfg)))
    out = {"render_s": bench_render.timed(render, (state,), reps)[1]}
    _progress(f"parts: render {out['render_s'] * 1e3:.2f} ms")
    for name, kw in (("no_render", {}), ("nav_no_render", {"interactions": False})):
        fn = jax.jit(jax.vmap(functools.partial(E.step, cfg, observe_now=False, **kw)))
        out[f"{name}_s"] = bench_render.timed(fn, (state, acts, pts), reps)[1]
        _progress(f"parts: {name} {out[f'{name}_s'] * 1e3:.2f} ms")
    return out


def _progress(line: str) -> None:
    """One finished measurement on stderr, at once (a killed run still shows what it timed)."""
    print(line, file=sys.stderr, flush=True)
