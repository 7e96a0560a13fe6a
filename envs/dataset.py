"""Dataset splits: generation from a seed, deterministic files, and safe loading.

A dataset folder holds `episodes.npz` (plain arrays, written with fixed zip timestamps so the
same seed gives the same bytes; loaded with `allow_pickle=False`) and `manifest.json` (the
generator version, family, split, seed, counts and the SHA-256 of the npz). Scene-level
arrays are stored once per scene; episode arrays carry a `scene_index`.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import io
import json
import multiprocessing
import os
import sys
import zipfile

import numpy as np

from envs import fields as fl
from envs import levels as lv
from envs.interaction import RULES
from envs import template as tp
from envs.scene import generate_scene
from envs.tasks import REJECTIONS, SceneTasks, change_slot

GENERATOR_VERSION = "2.0"  # 2.0: tasks feasible under the env's RoomR 2023 rules
# 1.2: mrmir change counts cycle over apartments
FAMILIES = ("roomr", "mrmir")
SPLITS = ("train", "val", "test")
SCENES = {"roomr": {"train": 80, "val": 20, "test": 20},
          "mrmir": {"train": 5000, "val": 500, "test": 500}}
EPISODES_PER_SCENE = {"roomr": 50, "mrmir": 1}
SCENE_KEYS = ("geom_size", "geom_pos", "geom_quat", "geom_rgba", "geom_rbound", "geom_texture",
              "body_pos", "body_quat", "body_mass", "body_inertia", "obj_valid", "obj_half",
              "obj_family", "open_valid", "open_qmax", "open_piece", "area", "room_rects",
              "goal_qpos", "scene_seed", "reachable")
MAX_RECTS = 8
REACH_GRID = 96  # lattice cells per side of the stored reachable-floor mask (x = 0.25 i)
EPISODE_KEYS = ("episode_id", "scene_index", "episode_index", "start_qpos", "agent_start",
                "moved", "open_changed", "start_energy", "explore_budget", "nav_budget",
                "open_toggle", "rejected")
# open_toggle (E, O): the openness OPEN_CLOSE toggles to; rejected (E, len(REJECTIONS)): the
# draws each reason turned down before the episode's task was kept


class DatasetError(ValueError):
    """A dataset request or file that cannot be used; the message is one sentence."""


def check_request(family: str, split: str, episodes: int | None) -> int:
    """Validates a request; returns the number of episodes it covers."""
    if family not in FAMILIES:
        raise DatasetError(f"Unknown dataset '{family}'; known: {', '.join(FAMILIES)}.")
    if split not in SPLITS:
        raise DatasetError(f"Unknown split '{split}'; known: {', '.join(SPLITS)}.")
    total = SCENES[family][split] * EPISODES_PER_SCENE[family]
    if episodes is None:
        return total
    if episodes <= 0 or episodes > total:
        raise DatasetError(f"--episodes must be between 1 and {total} for {family}/{split}, "
                           f"got {episodes}.")
    return int(episodes)


def _seed_seq(seed, family, split, *idx):
    """The seed of a draw; `family` is a template family (the hard level's streams are
    their own: index + 10)."""
    code = FAMILIES.index(lv.task_family(family)) + 10 * lv.LEVELS.index(lv.level_of(family))
    return np.random.SeedSequence([int(seed), code, SPLITS.index(split), *map(int, idx)])


PHYSICS = ("c", "mjx")
MJX_SETTLE_STEPS = 300  # 1.5 s at the template's 5 ms timestep


def _mjx_settle(family, f, rects, qposes):
    """Settles configurations of one scene in one batched `mjx.step` program."""
    import jax.numpy as jnp

    from envs import mjx_model, physics

    n = len(qposes)
    pad = -(-n // 16) * 16  # a few batch shapes only, so few compilations
    q = np.stack(list(qposes) + [qposes[0]] * (pad - n)).astype(np.float32)
    dev = mjx_model.device_fields(f)
    fields = {k: jnp.broadcast_to(v, (pad,) + v.shape) for k, v in dev.items()}
    fields["room_rects"] = jnp.broadcast_to(jnp.asarray(rects, jnp.float32), (pad,) + rects.shape)
    active = jnp.broadcast_to(jnp.asarray(f["obj_valid"].astype(bool)), (pad, len(f["obj_valid"])))
    out, ok, _ = physics.batched_settle(family, MJX_SETTLE_STEPS)(fields, jnp.asarray(q), active)
    return np.asarray(out, np.float64)[:n], np.asarray(ok)[:n]


def generate_scene_episodes(family: str, split: str, seed: int, scene_index: int,
                            episode_indices: list[int], physics: str = "c"):
    """One scene and the requested episodes of it (deterministic); `family` is a template
    family (`envs.levels`: 'roomr', 'roomr_hard', ...).

    With `physics="mjx"` the goal and every start configuration are settled (and validated)
    by batched `mjx.step`, one program for all of a scene's episodes; invalid ones are
    redrawn. With "c" (the default) MuJoCo's C `mj_step` settles them one by one.
    """
    for attempt in range(20):
        rng = np.random.default_rng(_seed_seq(seed, family, split, scene_index, attempt))
        scene = generate_scene(rng, family)
        f = fl.scene_fields(scene, rng).as_dict()
        st = SceneTasks(scene, f)
        if not st.goal_valid:
            continue
        rects = np.full((MAX_RECTS, 4), np.nan)
        rects[:len(scene.plan.rects)] = scene.plan.rects
        if physics == "mjx":
            q, ok = _mjx_settle(family, f, rects, [f["qpos"]])
            if not ok[0]:
                continue
            st.goal_qpos = q[0]
        tasks = {}
        pending = list(episode_indices)
        for round_ in range(4):
            for i in pending:
                t = st.draw(np.random.default_rng(_seed_seq(seed, family, split, scene_index,
                                                            attempt, 1_000 + i, round_)),
                            change_slot(lv.task_family(family), scene_index, i))
                if t is not None:
                    tasks[i] = t
            pending = [i for i in pending if i not in tasks]
            if physics == "mjx" and tasks:
                todo = [i for i in episode_indices if i in tasks and not tasks[i].mjx]
                q, ok = _mjx_settle(family, f, rects, [tasks[i].start_qpos for i in todo])
                goal_reach = st.reachable(st.goal_qpos)[2]
                for i, qi, oki in zip(todo, q, ok):
                    if oki:  # the re-settled start must still be undoable under the rules
                        xs, ys, reach = st.reachable(qi)
                        cells = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)
                        oki = not st.undo_fails(qi, tasks[i].moved, tasks[i].open_changed,
                                                cells[reach & goal_reach])
                    if oki:
                        tasks[i].start_qpos, tasks[i].mjx = qi, True
                    else:
                        del tasks[i]
                        pending.append(i)
            if not pending:
                break
        if len(tasks) == len(episode_indices):
            sc = {k: f[k] for k in SCENE_KEYS + fl.HARD_SCENE_KEYS if k in f}
            sc["goal_qpos"] = st.goal_qpos
            sc["scene_seed"] = np.array([scene_index, attempt])
            sc["room_rects"] = rects
            sc["reachable"] = _reachable_grid(st)
            return sc, [tasks[i] for i in episode_indices]
    raise RuntimeError(f"scene {scene_index} of {family}/{split} failed 20 attempts")


def _reachable_grid(st) -> np.ndarray:
    """(REACH_GRID, REACH_GRID) bool: lattice cells the agent can reach in the goal state."""
    xs, ys, reach = st.reachable(st.goal_qpos)
    out = np.zeros((REACH_GRID, REACH_GRID), bool)
    i = np.round(xs / 0.25).astype(int)
    j = np.round(ys / 0.25).astype(int)
    ii, jj = np.meshgrid(i, j, indexing="ij")
    keep = reach & (ii >= 0) & (jj >= 0) & (ii < REACH_GRID) & (jj < REACH_GRID)
    out[ii[keep], jj[keep]] = True
    return out


def _work(args):
    return generate_scene_episodes(*args)


# The environment of the generation worker processes: JAX on the CPU only, and no GPU memory
# taken (on a GPU machine each worker would otherwise initialise JAX on the GPU and ask for
# most of its memory: CUDA_ERROR_OUT_OF_MEMORY, BrokenProcessPool).
WORKER_ENV = {"JAX_PLATFORMS": "cpu", "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
              "CUDA_VISIBLE_DEVICES": ""}


@contextlib.contextmanager
def _environ(values: dict):
    """Sets environment variables for the block, then restores them (or removes them)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _cpu_worker_init():
    """Pool initializer: checks that the worker's JAX came up on the CPU only.

    A spawned child imports the parent's main module and then this one before the
    initializer runs, and importing this module already initialises JAX's backends
    (`envs.metrics` builds jnp constants at import), so only the environment the child was
    started with (`map_cpu_workers`) can keep it off the GPU; a worker started without it
    fails here with a clear message rather than the GPU running out of memory.
    """
    jax = sys.modules.get("jax")
    if jax is not None and jax.config.jax_platforms != WORKER_ENV["JAX_PLATFORMS"]:
        raise RuntimeError(f"generation worker started with jax_platforms="
                           f"{jax.config.jax_platforms!r}, not the CPU only; start workers "
                           "through envs.dataset.map_cpu_workers")


def worker_report(_=None) -> dict:
    """What a generation worker runs with: its pid, the environment and JAX's backend."""
    import jax

    return {"pid": os.getpid(), "env": {k: os.environ.get(k) for k in WORKER_ENV},
            "jax_platforms": jax.config.jax_platforms, "backend": jax.default_backend(),
            "platforms": sorted({d.platform for d in jax.devices()})}


def map_cpu_workers(fn, items, workers: int):
    """Yields `fn(item)` for each item, in order, computed by `workers` spawned processes
    that run JAX on the CPU only (`WORKER_ENV`).

    The variables are set in this process's environment while the pool is created and every
    item is submitted (a spawn-context pool starts its processes on submission, and a child
    inherits the environment it was started with, so it has them before it imports
    anything), then restored: this process's own JAX backend is not affected.
    """
    ctx = multiprocessing.get_context("spawn")
    items = list(items)
    with _environ(WORKER_ENV):
        pool = cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_cpu_worker_init)
        try:
            futures = [pool.submit(fn, it) for it in items]
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    try:
        for fut in futures:
            yield fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _cpu_device(on: bool):
    """A context in which JAX places new arrays and computations on the CPU (when `on`)."""
    if not on:
        return contextlib.nullcontext()
    import jax

    return jax.default_device(jax.devices("cpu")[0])


def generate(family: str, split: str, episodes: int | None = None, seed: int = 0,
             workers: int | None = None, progress=None, physics: str = "c",
             level: str = "standard") -> tuple[dict, dict]:
    """Generates the first `episodes` episodes of a split at `level` (`envs.levels`).
    Returns (arrays, manifest)."""
    n = check_request(family, split, episodes)
    if level not in lv.LEVELS:
        raise DatasetError(f"Unknown level '{level}'; known: {', '.join(lv.LEVELS)}.")
    tfam = lv.template_family(family, level)
    if physics not in PHYSICS:
        raise DatasetError(f"Unknown physics '{physics}'; known: {', '.join(PHYSICS)}.")
    per = EPISODES_PER_SCENE[family]
    jobs = []
    for s in range((n + per - 1) // per):
        jobs.append((tfam, split, seed, s, list(range(min(per, n - s * per))), physics))
    workers = workers or (min(os.cpu_count() or 1, len(jobs)) if len(jobs) >= 4 else 1)
    if physics == "mjx":
        workers = 1  # one process owns the accelerator; the batch is the parallelism
    if workers > 1:  # processes that keep off the accelerator (see `map_cpu_workers`)
        runs, place = map_cpu_workers(_work, jobs, workers), contextlib.nullcontext()
    else:
        # the C-physics path's few JAX computations (energies) run on the CPU here too, as in
        # the worker processes: a split is the same, array for array, on any machine and for
        # any worker count (`physics="mjx"` is meant for the accelerator)
        runs, place = map(_work, jobs), _cpu_device(physics == "c")
    results = []
    with place:
        for r in runs:
            results.append(r)
            if progress:
                progress(len(r[1]))
    arrays = {k: np.stack([np.asarray(r[0][k]) for r in results])
              for k in SCENE_KEYS + fl.HARD_SCENE_KEYS if k in results[0][0]}
    eps = [(s, i, t) for s, (_, ts) in enumerate(results) for i, t in enumerate(ts)]
    arrays["episode_id"] = np.array([s * per + i for s, i, _ in eps], np.int64)
    arrays["scene_index"] = np.array([s for s, _, _ in eps], np.int64)
    arrays["episode_index"] = np.array([i for _, i, _ in eps], np.int64)
    arrays["start_qpos"] = np.stack([t.start_qpos for *_, t in eps])
    arrays["agent_start"] = np.stack([t.agent_start for *_, t in eps]).astype(np.int32)
    arrays["moved"] = np.stack([t.moved for *_, t in eps])
    arrays["open_changed"] = np.stack([t.open_changed for *_, t in eps])
    arrays["start_energy"] = np.array([t.start_energy for *_, t in eps])
    arrays["explore_budget"] = np.array([t.explore_budget for *_, t in eps], np.int32)
    arrays["nav_budget"] = np.array([t.nav_budget for *_, t in eps], np.int32)
    arrays["open_toggle"] = np.stack([t.open_toggle for *_, t in eps]).astype(np.float32)
    arrays["rejected"] = np.array([[t.rejected.get(k, 0) for k in REJECTIONS]
                                   for *_, t in eps], np.int32).reshape(len(eps), len(REJECTIONS))
    for k, v in arrays.items():
        if v.dtype == np.float64:
            arrays[k] = v.astype(np.float32)
    manifest = {
        "generator_version": GENERATOR_VERSION, "rules": RULES, "family": family,
        "split": split, "level": level,
        "seed": int(seed), "num_episodes": int(n), "num_scenes": len(jobs), "physics": physics,
        "template_sha256": hashlib.sha256(tp.template_xml(tfam).encode()).hexdigest(),
        "rejections": list(REJECTIONS),
        "draws": {"kept": int(n), **{k: int(arrays["rejected"][:, j].sum())
                                     for j, k in enumerate(REJECTIONS)}},
    }
    return arrays, manifest


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for k in sorted(arrays):
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            b = io.BytesIO()
            np.lib.format.write_array(b, np.ascontiguousarray(arrays[k]), allow_pickle=False)
            z.writestr(info, b.getvalue())
    return buf.getvalue()


def dataset_files(arrays: dict, manifest: dict) -> list[tuple[str, bytes]]:
    """The files of a dataset folder, in the order to write them: `episodes.npz` (no pickled
    objects) and `manifest.json` (with the npz's SHA-256, which `load` checks). The caller
    writes them atomically (`eval.jobs.datasets.write_dataset`)."""
    data = _npz_bytes(arrays)
    manifest = dict(manifest, npz_sha256=hashlib.sha256(data).hexdigest(),
                    keys=sorted(arrays))
    return [("episodes.npz", data),
            ("manifest.json", (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())]


def load(path: str) -> tuple[dict, dict]:
    """Loads and verifies a dataset folder. Raises DatasetError with one sentence."""
    man_path = os.path.join(path, "manifest.json")
    npz_path = os.path.join(path, "episodes.npz")
    if not os.path.isdir(path):
        raise DatasetError(f"Dataset folder '{path}' does not exist.")
    try:
        with open(man_path) as fh:
            manifest = json.load(fh)
        family = manifest["family"]
        sha = manifest["npz_sha256"]
        keys = manifest["keys"]
    except (OSError, ValueError, KeyError, TypeError):
        raise DatasetError(f"'{man_path}' is missing or is not a cavr dataset manifest.") from None
    if family not in FAMILIES:
        raise DatasetError(f"'{man_path}' names unknown dataset '{family}'.")
    made = manifest.get("generator_version")
    if made != GENERATOR_VERSION or manifest.get("rules") != RULES:
        raise DatasetError(f"'{path}' was made by generator {made or 'of unknown version'} for "
                           f"rules {manifest.get('rules') or 'before ' + RULES}, but this "
                           f"version needs generator {GENERATOR_VERSION} ({RULES} rules); "
                           "regenerate it.")
    try:
        with open(npz_path, "rb") as fh:
            data = fh.read()
    except OSError:
        raise DatasetError(f"'{npz_path}' is missing or unreadable.") from None
    if hashlib.sha256(data).hexdigest() != sha:
        raise DatasetError(f"'{npz_path}' is truncated or modified (its SHA-256 does not match "
                           "the manifest).")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception:
        raise DatasetError(f"'{npz_path}' is not a readable npz archive.") from None
    if sorted(arrays) != sorted(keys) or set(SCENE_KEYS + EPISODE_KEYS) - set(arrays):
        raise DatasetError(f"'{npz_path}' does not hold the arrays its manifest lists.")
    level = manifest.get("level", "standard")  # datasets made before levels: standard
    if level not in lv.LEVELS:
        raise DatasetError(f"'{man_path}' names unknown level '{level}'.")
    manifest["level"] = level
    if manifest.get("template_sha256") != hashlib.sha256(
            tp.template_xml(lv.template_family(family, level)).encode()).hexdigest():
        raise DatasetError(f"'{path}' was made for another version of the {family} template; "
                           "regenerate it.")
    return arrays, manifest


def template_family_of(manifest: dict) -> str:
    """The template family a loaded dataset's rooms fill (`envs.levels`)."""
    return lv.template_family(manifest["family"], manifest.get("level", "standard"))


def episode_fields(arrays: dict, e: int) -> dict:
    """Scene fields of episode row `e` (as `SceneFields.as_dict()` plus goal/start qpos)."""
    s = int(arrays["scene_index"][e])
    out = {k: arrays[k][s] for k in SCENE_KEYS}
    for k in EPISODE_KEYS:
        out[k] = arrays[k][e]
    return out
