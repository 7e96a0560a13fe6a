"""Benchmark: fast ray caster (``envs.render``) against vmapped ``mjx.ray`` (``envs.render_ref``).

    cavr bench render --batch 64 --resolution 64 --chunks 1,pallas --json out.json

Both paths render the same batch of rooms in the same run (warm-up, then the median of
several timed repetitions with ``block_until_ready``). The fast path is timed in each
variant a ``--chunks`` value names (``parse_variant``): a scan chunk size or a Pallas
kernel with its tiling. The scene comes from a builder function ``scene_fn(batch, seed) ->
BenchScene``; ``default_scene`` is a test-like room of about 100 geoms until the procedural
room template exists (``run(scene_fn=...)``).
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from envs.quiet_mjx import mjx

from envs.camera import CameraConfig
from envs.raycast_pallas import TileSpec, tile_visits
from envs.render import geom_table_from_model, grid_cast, render, render_batch, table_axes
from envs.render_ref import render_ref_batch


@dataclasses.dataclass(frozen=True)
class FastVariant:
    """One setting of the fast path: ``render(..., kernel=kernel, chunk=chunk, tiles=tiles)``.

    Attributes:
      name: the ``--chunks`` value it comes from, as the record's keys spell it ("1", "None",
        "pallas", ...).
      kernel: ``envs.render.KERNELS`` entry; chunk: the scan kernel's candidates per scan
        step; tiles: the Pallas kernels' ``TileSpec``.
    """

    name: str
    kernel: str = "scan"
    chunk: int | None = 1
    tiles: TileSpec = TileSpec()


# the Pallas ``--chunks`` values: the kernel and its tiling
PALLAS_VARIANTS = {
    "pallas": FastVariant("pallas", "pallas"),
    "pallas-nocull": FastVariant("pallas-nocull", "pallas", tiles=TileSpec(cull=False)),
    "pallas-t8": FastVariant("pallas-t8", "pallas", tiles=TileSpec(tile=8)),
    "pallas-shade": FastVariant("pallas-shade", "pallas-shade"),
}


def parse_variant(s: str) -> FastVariant:
    """The fast-path variant a ``--chunks`` value names: a positive integer or "none" (the
    scan kernel with that chunk; none: a whole geom type at once) or a key of
    ``PALLAS_VARIANTS``; ValueError otherwise."""
    s = s.strip().lower()
    if s in PALLAS_VARIANTS:
        return PALLAS_VARIANTS[s]
    chunk = None if s == "none" else int(s)
    if chunk is not None and chunk <= 0:
        raise ValueError(f"a chunk must be positive, got {s}")
    return FastVariant(str(chunk), "scan", chunk)


@dataclasses.dataclass
class BenchScene:
    """A batch of rooms of one model template.

    Attributes:
      model: compiled MuJoCo model (declares a ``<material>``; geoms plane/box/sphere/capsule).
      qpos: (B, nq) joint positions per room.
      poses: (B, 5) camera poses.
      geom_size: optional (B, G, 3) per-room sizes.
      texture: optional (G, 4) or (B, G, 4) texture parameters.
      active: optional (G,) or (B, G) bool.
      capacity: optional per-type candidate counts (``envs.observe.render_capacity``); the
        fast path is then timed with and without them (keys ``<chunk>`` and ``<chunk>+cap``).
    """

    model: mujoco.MjModel
    qpos: np.ndarray
    poses: np.ndarray
    geom_size: np.ndarray | None = None
    texture: np.ndarray | None = None
    active: np.ndarray | None = None
    capacity: tuple[int, ...] | None = None


def _room_xml(rng: np.random.Generator, n_objects: int) -> str:
    """A 8 m x 6 m room: floor, ceiling, walls, furniture, a drawer, a door, free objects."""
    f = lambda v: " ".join(f"{x:.4f}" for x in v)
    geoms = [
        '<geom type="plane" size="0 0 0.1" rgba="0.6 0.55 0.5 1"/>',
        '<geom type="box" pos="0 0 3.05" size="4 3 0.05" rgba="0.9 0.9 0.9 1"/>',
    ]
    for pos, size in [((4.05, 0, 1.5), (0.05, 3, 1.5)), ((-4.05, 0, 1.5), (0.05, 3, 1.5)),
                      ((0, 3.05, 1.5), (4, 0.05, 1.5)), ((0, -3.05, 1.5), (4, 0.05, 1.5))]:
        geoms.append(f'<geom type="box" pos="{f(pos)}" size="{f(size)}" rgba="0.8 0.8 0.7 1"/>')
    for _ in range(10):
        s = rng.uniform([0.2, 0.2, 0.2], [0.8, 0.5, 0.5])
        p = (*rng.uniform([-3.2, -2.4], [3.2, 2.4]), s[2])
        geoms.append(f'<geom type="box" pos="{f(p)}" size="{f(s)}" '
                     f'euler="0 0 {rng.uniform(0, 180):.1f}" rgba="{f(rng.uniform(0.2, 1, 3))} 1"/>')
    bodies = [
        (
            '<body pos="3.5 2 0.4"><joint type="slide" axis="1 0 0" range="-0.4 0"/>'
            '<geom type="box" size="0.3 0.4 0.1" rgba="0.5 0.3 0.2 1"/></body>'
        ),
        (
            '<body pos="-3.9 -1 0"><joint type="hinge" axis="0 0 1" range="0 1.57"/>'
            '<geom type="box" pos="0 0.45 1" size="0.03 0.45 1" rgba="0.4 0.25 0.1 1"/></body>'
        ),
    ]
    for i in range(n_objects):
        kind = i % 3
        rgba = f"{f(rng.uniform(0.1, 1, 3))} 1"
        if kind == 0:
            g = f'<geom type="box" size="{f(rng.uniform(0.04, 0.2, 3))}" rgba="{rgba}"/>'
        elif kind == 1:
            g = f'<geom type="sphere" size="{rng.uniform(0.04, 0.2):.4f}" rgba="{rgba}"/>'
        else:
            g = (f'<geom type="capsule" size="{rng.uniform(0.03, 0.1):.4f} '
                 f'{rng.uniform(0.05, 0.2):.4f}" rgba="{rgba}"/>')
        bodies.append(f'<body name="obj{i}"><freejoint/>{g}</body>')
    return ('<mujoco><asset><material name="default"/></asset><worldbody>'
            + "".join(geoms) + "".join(bodies) + "</worldbody></mujoco>")


def default_scene(batch: int, seed: int = 0, n_objects: int = 84) -> BenchScene:
    """Test-like room of ~100 geoms; rooms differ in object poses, sizes, joints, camera."""
    rng = np.random.default_rng(seed)
    model = mujoco.MjModel.from_xml_string(_room_xml(rng, n_objects))
    qpos = np.tile(model.qpos0, (batch, 1))
    qpos[:, 0] = rng.uniform(-0.4, 0.0, batch)  # drawer
    qpos[:, 1] = rng.uniform(0.0, 1.57, batch)  # door
    obj = qpos[:, 2:].reshape(batch, n_objects, 7)
    obj[..., :2] = rng.uniform([-3.5, -2.5], [3.5, 2.5], (batch, n_objects, 2))
    obj[..., 2] = rng.uniform(0.1, 1.5, (batch, n_objects))
    quat = rng.normal(size=(batch, n_objects, 4))
    obj[..., 3:] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    qpos[:, 2:] = obj.reshape(batch, -1)
    poses = np.stack([
        rng.uniform(-3, 3, batch), rng.uniform(-2, 2, batch), np.full(batch, 1.5),
        rng.integers(0, 4, batch) * (np.pi / 2), rng.integers(-2, 2, batch) * (np.pi / 6),
    ], axis=1).astype(np.float32)
    scale = np.ones((batch, model.ngeom, 1), np.float32)
    scale[:, model.ngeom - n_objects:] = rng.uniform(0.8, 1.2, (batch, n_objects, 1))
    texture = np.zeros((model.ngeom, 4), np.float32)
    texture[:, 0] = np.arange(model.ngeom) % 3
    texture[:, 1:] = (4.0, 0.4, 0.0)
    return BenchScene(model, qpos, poses, geom_size=model.geom_size[None] * scale,
                      texture=texture)


def timed(fn, args, reps: int) -> tuple[float, float]:
    """(compile + first run seconds, median seconds of ``reps`` timed runs)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)




def _prepared(scene: BenchScene):
    """(mjx model, batched kinematics data, geom table without capacity, sizes, poses)."""
    mx = mjx.put_model(scene.model)
    d0 = mjx.make_data(mx)
    data = jax.jit(jax.vmap(lambda q: mjx.kinematics(mx, d0.replace(qpos=q))))(
        jnp.asarray(scene.qpos, jnp.float32))
    size = None if scene.geom_size is None else jnp.asarray(scene.geom_size, jnp.float32)
    table = geom_table_from_model(scene.model, texture=scene.texture, active=scene.active,
                                  size=size)
    return mx, data, table, size, jnp.asarray(scene.poses, jnp.float32)


def run(batch: int, resolution: int, reps: int = 5,
        variants=(FastVariant("1"), FastVariant("8", chunk=8)), scene_fn=default_scene,
        seed: int = 0, skip_ref: bool = False) -> dict:
    """Times both paths on one batch, the fast one in each of `variants` (``FastVariant``s,
    e.g. from ``parse_variant``); returns the result record."""
    scene = scene_fn(batch, seed)
    cfg = CameraConfig(resolution=resolution)
    mx, data, table, size, poses = _prepared(scene)
    dev = jax.devices()[0]
    rec = {"device": f"{dev.platform}:{dev.device_kind}", "batch": batch,
           "resolution": resolution, "ngeom": int(scene.model.ngeom), "reps": reps,
           "jax": jax.__version__, "fast": {}}
    rec["capacity"] = None if scene.capacity is None else list(scene.capacity)
    for v in variants:
        pallas = v.kernel != "scan"
        caps = (None,) + (() if scene.capacity is None else (scene.capacity,))
        for cap in caps[-1:] if pallas else caps:  # Pallas: capacity only
            tb = dataclasses.replace(table, capacity=cap)
            fast = jax.jit(lambda xp, xm, t, p, v=v: render_batch(
                xp, xm, t, p, cfg, kernel=v.kernel, chunk=v.chunk, tiles=v.tiles))
            name = v.name + ("+cap" if cap else "")
            try:
                first, med = timed(fast, (data.geom_xpos, data.geom_xmat, tb, poses), reps)
            except Exception as e:  # the experimental kernel may not lower on a backend
                if not pallas:
                    raise
                rec["fast"][name] = {"error": f"{type(e).__name__}: {str(e)[:2000]}"}
                continue
            rec["fast"][name] = {"fps": batch / med, "median_s": med, "first_s": first}
        if pallas and v.tiles.cull:
            rec.setdefault("tile_tests_fraction", {})[v.name] = tile_tests_fraction(
                data, table, poses, cfg, v.tiles.tile, scene.capacity)
    best = max((k for k in rec["fast"] if "fps" in rec["fast"][k]),
               key=lambda k: rec["fast"][k]["fps"])
    rec["fast_best_chunk"], rec["fast_fps"] = best, rec["fast"][best]["fps"]
    if not skip_ref:
        active = None if scene.active is None else jnp.broadcast_to(
            jnp.asarray(scene.active), (batch, scene.model.ngeom))
        ref = jax.jit(lambda d, p, s, a: render_ref_batch(mx, d, p, cfg, geom_size=s, active=a))
        first, med = timed(ref, (data, poses, size, active), reps)
        rec["ref"] = {"fps": batch / med, "median_s": med, "first_s": first}
        rec["ref_fps"] = batch / med
        rec["ratio"] = rec["fast_fps"] / rec["ref_fps"]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    rec["peak_bytes"] = None if not stats else stats.get("peak_bytes_in_use")
    return rec


def tile_tests_fraction(data, table, poses, cfg, tile, capacity, rooms: int = 8) -> float:
    """Mean fraction of (tile, candidate) pairs the culled Pallas kernel tests, over the
    first `rooms` rooms of the batch (with the render capacity)."""
    from envs.camera import camera_basis

    tb = dataclasses.replace(table, capacity=capacity)
    axes = table_axes(tb)
    batched = [k for k in ("size", "rgba", "texture", "active") if getattr(axes, k) == 0]
    fractions = []
    for b in range(min(rooms, poses.shape[0])):
        room = dataclasses.replace(tb, **{k: getattr(tb, k)[b] for k in batched})
        seen = tile_visits(data.geom_xpos[b], data.geom_xmat[b], room, poses[b, :3],
                           camera_basis(poses[b]), cfg.height, cfg.width, cfg.focal_px, tile)
        fractions.append(seen.mean())
    return float(np.mean(fractions))


def phases(batch: int, resolution: int, variant: FastVariant, reps: int = 5,
           scene_fn=default_scene, seed: int = 0) -> dict:
    """Where a frame's time goes in `variant`: the nearest-hit search alone (for
    "pallas-shade", the Pallas search) and the whole render (shading and outputs = render -
    search), each jitted and timed on its own, plus XLA's cost analysis (flops, bytes
    accessed) of each program. Uses the scene's render capacity when it has one."""
    v = variant
    scene = scene_fn(batch, seed)
    cfg = CameraConfig(resolution=resolution)
    _, data, table, _, poses = _prepared(scene)
    table = dataclasses.replace(table, capacity=scene.capacity)
    axes = (0, 0, table_axes(table), 0)

    kw = {"kernel": v.kernel, "chunk": v.chunk, "tiles": v.tiles}
    programs = {
        "search": lambda xp, xm, tb, p: grid_cast(xp, xm, tb, p, cfg, **kw)[:2],
        "render": lambda xp, xm, tb, p: render(xp, xm, tb, p, cfg, **kw),
    }
    dev = jax.devices()[0]
    rec = {"device": f"{dev.platform}:{dev.device_kind}", "batch": batch,
           "resolution": resolution, "variant": v.name, "kernel": v.kernel,
           "chunk": v.chunk if v.kernel == "scan" else v.name, "reps": reps,
           "jax": jax.__version__,
           "capacity": None if scene.capacity is None else list(scene.capacity), "phases": {}}
    args = (data.geom_xpos, data.geom_xmat, table, poses)
    for name, fn in programs.items():
        prog = jax.jit(jax.vmap(fn, in_axes=axes))
        first, med = timed(prog, args, reps)
        cost = prog.lower(*args).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        rec["phases"][name] = {
            "median_s": med, "fps": batch / med, "first_s": first,
            "flops": None if not cost else cost.get("flops"),
            "bytes_accessed": None if not cost else cost.get("bytes accessed")}
    ph = rec["phases"]
    rec["share"] = {"search": ph["search"]["median_s"] / ph["render"]["median_s"],
                    "shading": 1.0 - ph["search"]["median_s"] / ph["render"]["median_s"]}
    for name, p in ph.items():
        if p["flops"] and p["median_s"]:
            p["achieved_tflops"] = p["flops"] / p["median_s"] / 1e12
            p["achieved_tb_per_s"] = (p["bytes_accessed"] or 0) / p["median_s"] / 1e12
    return rec
