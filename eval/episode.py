"""The whole episode as one jit-compiled program: walkthrough, unshuffle retrace, matching,
rearrangement, settling and the RoomR metrics, for one room (vmapped over rooms outside).

Stages are `lax.scan`s of fixed length, so every room of a batch stays in lockstep; a room that
is done idles under a mask. Agents: `cavr` (closer-aligned-retrace walkthrough, diff-cloud,
entities, matching), `coverage` (the same with the coverage walkthrough), `category` (CAVR,
but entities carry a ground-truth shape-family label, optionally noisy, and only same-label
pairs match: a stand-in for detector-based methods), `oracle` (true changes handed to the same
executor: the executor's ceiling). Families: `roomr` (one room) and `mrmir` (apartments; the
walkthrough budget is the task's, capped at `walk_steps`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cavr_jax import changes, entities, executor, exploration, features, retrace
from cavr_jax.geometry import Intrinsics
from cavr_jax.mapping import MapConfig
from cavr_jax.matching import MODES as MATCH_MODES
from cavr_jax.planning import LatticeConfig
from envs import env as E
from envs import metrics as mt
from envs import template as tp
from envs import truth
from envs.batching import per_room
from envs.camera import CameraConfig, backproject
from envs.objects import FAMILIES as SHAPE_FAMILIES

AGENTS = ("cavr", "coverage", "category", "oracle")
MAP_CELLS = {"roomr": 256, "mrmir": 512}  # 5 cm cells per side: 12.8 m and 25.6 m
# --set render_kernel -> EnvConfig.render_chunk
RENDER_KERNELS = {"scan": 1, "pallas": "pallas", "pallas-shade": "pallas-shade"}
CATEGORY_RADIUS = 0.5  # an entity takes the label of the nearest object within this (metres)


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static configuration of the episode program (shapes and stage lengths)."""

    agent: str = "cavr"
    resolution: int = 32
    walk_steps: int = 300
    unshuffle_steps: int = 300
    rearrange_steps: int = 300
    max_goals: int = 6
    map_cells: int = 0  # per side, 5 cm cells; 0: the family's default (MAP_CELLS)
    diff_capacity: int = 2048
    max_entities: int = 8
    match_method: str = "hungarian"
    settle_steps: int = 100
    use_encoder: bool = True
    family: str = "roomr"
    render_capacity: tuple[int, ...] | None = None  # from the dataset (`for_dataset`)
    render_kernel: str = "scan"  # frame search: scan, pallas, pallas-shade (RENDER_KERNELS)

    def __post_init__(self):
        from cavr_jax.matching import METHODS

        for name, value, allowed in (("agent", self.agent, AGENTS),
                                     ("family", self.family, tuple(MAP_CELLS)),
                                     ("match_method", self.match_method, METHODS),
                                     ("render_kernel", self.render_kernel, RENDER_KERNELS)):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got '{value}'")

    def env(self) -> E.EnvConfig:
        return E.EnvConfig(self.family, CameraConfig(resolution=self.resolution),
                           render_capacity=self.render_capacity,
                           render_chunk=RENDER_KERNELS[self.render_kernel])

    def for_dataset(self, arrays: dict) -> EpisodeConfig:
        """This config with the renderer's per-type candidate counts of the dataset's rooms
        (exact for every room of `arrays`; see `envs.observe.render_capacity`)."""
        from envs.observe import render_capacity

        cap = render_capacity(self.family, np.asarray(arrays["geom_rgba"]))
        return dataclasses.replace(self, render_capacity=cap)

    def layout(self):
        return tp.template_model(self.family)[1]

    def explore(self) -> exploration.ExploreConfig:
        # Lattice cell a <-> world 0.25 (a - 1): cell centres on the simulator's lattice.
        n = self.map_cells or MAP_CELLS[self.family]
        m = MapConfig(shape=(n, n), origin=(-0.275, -0.275))
        return exploration.ExploreConfig(
            map=m, lattice=LatticeConfig(), intr=Intrinsics(self.resolution, self.resolution),
            budget=self.walk_steps, retrace_budget=self.unshuffle_steps)

    def diff(self) -> changes.DiffCloudConfig:
        return changes.DiffCloudConfig(capacity=self.diff_capacity,
                                       feat_dim=features.DEFAULT_FEATURES.dim)


class Params(NamedTuple):
    """Traced agent parameters (a sweep vmaps over any of them)."""

    epsilon_d: jax.Array
    change_threshold: jax.Array
    dbscan_eps: jax.Array
    dbscan_min_samples: jax.Array
    min_weight: jax.Array
    label_noise: jax.Array  # category baseline: probability that a label is replaced at random
    match_weights: jax.Array  # index into cavr_jax.matching.MODES: uniform, visual, geometric, both


def default_params() -> Params:
    return Params(jnp.float32(1.5), jnp.float32(0.05), jnp.float32(0.1), jnp.int32(3),
                  jnp.float32(-jnp.inf), jnp.float32(0.0), jnp.int32(MATCH_MODES.index("both")))


PARAM_NAMES = Params._fields
INT_PARAMS = ("dbscan_min_samples", "match_weights")


def _walkthrough_truth(close, seen, obs, cfg: EpisodeConfig):
    """Ground-truth walkthrough diagnostics of one frame (its pixels back-projected once).

    `close`: per-object minimum horizontal distance from which a pixel of it has been seen;
    `seen`: the 0.25 m lattice cells in which a floor point has been seen."""
    lay = cfg.layout()
    gid = obs["_geom_id"].reshape(-1)
    pts = backproject(obs["depth"], obs["pose"], cfg.env().camera).reshape(-1, 3)
    geom_obj = jnp.asarray(E._static(cfg.family)["geom_obj"])
    slot = jnp.where(gid >= 0, geom_obj[jnp.maximum(gid, 0)], -1)
    d = jnp.linalg.norm(pts[:, :2] - obs["pose"][:2], axis=-1)
    close = close.at[jnp.where(slot >= 0, slot, lay.cap.objects)].min(d, mode="drop")
    ij = jnp.round(pts[:, :2] / 0.25).astype(jnp.int32)
    n = seen.shape[0]
    floors = jnp.asarray(np.atleast_1d(lay.floor))
    ok = (gid[:, None] == floors).any(-1) & (ij >= 0).all(-1) & (ij < n).all(-1)
    ij = jnp.where(ok[:, None], ij, n)
    return close, seen.at[ij[:, 0], ij[:, 1]].set(True, mode="drop")


def _coverage(seen, task: E.Task):
    reach = task.fields["reachable"]
    return jnp.sum(seen & reach) / jnp.maximum(reach.sum(), 1)


def _oracle_goals(cfg: EpisodeConfig, task: E.Task):
    lay = cfg.layout()
    start, _ = truth.object_poses(lay, task.start_qpos)
    goal, _ = truth.object_poses(lay, task.goal_qpos)
    moved = task.fields["obj_valid"] & (jnp.linalg.norm(start - goal, axis=-1) > 1e-3)
    xs, _ = E._kinematics(cfg.env(), task.fields, task.start_qpos)
    og = jnp.asarray(lay.openable_geoms)
    oq = jnp.asarray(lay.openable_qpos)
    ochg = task.fields["open_valid"] & (jnp.abs(task.start_qpos[oq] - task.goal_qpos[oq]) > 1e-6)
    pick = jnp.concatenate([start, xs[og]])
    place = jnp.concatenate([goal, xs[og]])
    valid = jnp.concatenate([moved, ochg])
    order = jnp.argsort(~valid, stable=True)[: cfg.max_goals]
    return pick[order], place[order], valid[order]


def category_labels(cfg: EpisodeConfig, task: E.Task, centroid, valid, qpos, noise, key):
    """Ground-truth shape family of each entity (the nearest object's, within
    `CATEGORY_RADIUS` of its centroid at `qpos`; -1 when none), each replaced by a uniformly
    random family with probability `noise`."""
    centre, _ = truth.object_poses(cfg.layout(), qpos)
    ok = task.fields["obj_valid"]
    d = jnp.linalg.norm(centroid[:, None, :] - centre[None], axis=-1)
    d = jnp.where(ok[None], d, jnp.inf)
    near = jnp.argmin(d, axis=1)
    label = jnp.where(d.min(axis=1) <= CATEGORY_RADIUS, task.fields["obj_family"][near], -1)
    k1, k2 = jax.random.split(key)
    flip = jax.random.uniform(k1, label.shape) < noise
    rand = jax.random.randint(k2, label.shape, 0, len(SHAPE_FAMILIES))
    return jnp.where(valid, jnp.where(flip, rand, label), -1)


def _walkthrough(cfg: EpisodeConfig, params: Params, task: E.Task, key, keep: str):
    """The walkthrough stage: (final env state, agent state, closest distance per object,
    floor cells seen, per-step records). `keep` (static): "none", "frames" (depth, rgb,
    pose per step, for the unshuffle's aligned frames) or "record" (frames and figure data).
    """
    ecfg, xcfg = cfg.env(), cfg.explore()
    zero3 = jnp.zeros(3, jnp.float32)
    xparams = exploration.ExploreParams(params.epsilon_d, task.fields["explore_budget"])
    walk_fn = exploration.coverage_step if cfg.agent == "coverage" else exploration.explore_step

    def body(carry, _):
        ws, ag, close, floor = carry
        ws = E.observed(ecfg, ws)  # the one render of the body (reset and step leave it)
        obs = ws.obs
        close, floor = _walkthrough_truth(close, floor, obs, cfg)
        ag, a = walk_fn(ag, E.agent_view(obs), xparams, xcfg)
        rec = None if keep == "none" else (obs["depth"], obs["rgb"], obs["pose"])
        if keep == "record":
            rec = rec + ({"observation_distance": ag.map.observation_distance,
                          "obstacle": ag.map.obstacle, "action": a, "done": ws.done},)
        return (E.step(ecfg, ws, a, zero3, interactions=False, observe_now=False), ag, close,
                floor), rec

    init = (E.reset(ecfg, task, E.WALKTHROUGH, observe_now=False),
            exploration.init_agent_state(xcfg, key),
            jnp.full(cfg.layout().cap.objects, jnp.inf),
            jnp.zeros(task.fields["reachable"].shape, bool))
    init = per_room(init, key)
    (ws, ag, close, floor), rec = jax.lax.scan(body, init, None, length=cfg.walk_steps + 1)
    return ws, ag, close, floor, rec


def run_episode(cfg: EpisodeConfig, params: Params, task: E.Task, encoder_params, key,
                record: bool = False):
    """One episode of one room. Returns a dict of metrics and diagnostics (scalars); with
    `record` (static) also a dict of per-step records for figures (`eval.jobs.visualize`)."""
    ecfg, xcfg, dcfg = cfg.env(), cfg.explore(), cfg.diff()
    zero3 = jnp.zeros(3, jnp.float32)
    lay = cfg.layout()
    key_walk, key_label = jax.random.split(key)
    ws, ag, close, floor, walk_rec = _walkthrough(cfg, params, task, key_walk,
                                                  "record" if record else "frames")
    wd, wr, wp = walk_rec[:3]

    def unsh_body(carry, _):
        us, ag, cloud = carry
        us = E.observed(ecfg, us)
        obs = us.obs
        ag, a = retrace.retrace_step(ag, E.agent_view(obs), xcfg)
        k = ag.align[jnp.maximum(ag.u - 1, 0)]
        kk = jnp.clip(k, 0, wd.shape[0] - 1)
        cloud = changes.update_diff_cloud(
            # features of the aligned walkthrough frame, computed here rather than stored for
            # every frame: (T_w, H, W, F) float32 would be the largest buffer of the episode
            cloud, wd[kk], features.pixel_features(wr[kk]), wp[kk], obs["depth"],
            features.pixel_features(obs["rgb"]), obs["pose"], k >= 0, xcfg.intr,
            params.change_threshold, dcfg)
        rec = k >= 0
        if record:
            rec = {"aligned": k >= 0, "frame": k, "pose": obs["pose"], "rgb": obs["rgb"],
                   "moved_count": cloud.moved.count, "protruding_count": cloud.protruding.count,
                   "done": us.done}
        return (E.step(ecfg, us, a, zero3, interactions=False, observe_now=False), ag,
                cloud), rec

    us = E.reset(ecfg, task, E.UNSHUFFLE, observe_now=False)
    start_state = E.final_metric_states(ecfg, us)
    ag = retrace.start_retrace(ag, xcfg)
    cloud = changes.empty_diff_cloud(dcfg)
    (us, ag, cloud), unsh_rec = jax.lax.scan(unsh_body, per_room((us, ag, cloud), key), None,
                                             length=cfg.unshuffle_steps + 1)
    aligned = unsh_rec["aligned"] if record else unsh_rec
    unshuffle_steps = us.steps

    ent_cfg = entities.EntityConfig(max_entities=cfg.max_entities,
                                    use_encoder=cfg.use_encoder and encoder_params is not None)
    moved, prot = entities.cloud_entities(cloud, params.dbscan_eps, params.dbscan_min_samples,
                                          ent_cfg, encoder_params)
    r2c = jnp.full(moved.valid.shape, -1, jnp.int32)
    if cfg.agent == "oracle":
        pick, place, valid = _oracle_goals(cfg, task)
        matches = valid.sum()
    else:
        allowed = None
        if cfg.agent == "category":
            km, kp = jax.random.split(key_label)
            lm = category_labels(cfg, task, moved.centroid, moved.valid, task.goal_qpos,
                                 params.label_noise, km)
            lp = category_labels(cfg, task, prot.centroid, prot.valid, task.start_qpos,
                                 params.label_noise, kp)
            allowed = (lm[:, None] == lp[None, :]) & (lm[:, None] >= 0)
        r2c = entities.match_entities(moved, prot, params.match_weights, cfg.match_method,
                                      params.min_weight, allowed=allowed)
        ok = (r2c >= 0) & moved.valid
        # Matched pairs first; then protruding entities left unmatched (an opened drawer or
        # door shows up as protruding only): the executor tries to pick them up and opens /
        # closes them when that fails.
        used = jnp.zeros(prot.valid.shape[0] + 1, bool).at[jnp.where(ok, r2c, -1)].set(True)
        lone = prot.valid & ~used[:-1]
        pick = jnp.concatenate([prot.centroid[jnp.maximum(r2c, 0)], prot.centroid])
        place = jnp.concatenate([moved.centroid, prot.centroid])
        valid = jnp.concatenate([ok, lone])
        order = jnp.argsort(~valid, stable=True)[: cfg.max_goals]
        pick, place, valid = pick[order], place[order], valid[order]
        matches = ok.sum()

    nav_budget = task.fields["nav_budget"]  # per-object navigation budget of the task
    ex = executor.init_exec_state(pick, place, valid, xcfg)
    us = us.replace(done=jnp.bool_(False), steps=jnp.int32(0))

    def rearr_body(carry, _):
        us, ag, ex = carry
        us = E.observed(ecfg, us)
        ag, ex, a, pt = executor.exec_step(ag, ex, E.agent_view(us.obs), nav_budget, xcfg)
        rec = None
        if record:
            rec = {"pose": us.obs["pose"], "rgb": us.obs["rgb"], "action": a, "held": us.held,
                   "goal": ex.goal, "done": us.done}
        return (E.step(ecfg, us, a, pt, observe_now=False), ag, ex), rec

    (us, ag, ex), rearr_rec = jax.lax.scan(rearr_body, per_room((us, ag, ex), key), None,
                                           length=cfg.rearrange_steps)
    rearrange_steps = us.steps
    us = E.settle_state(ecfg, us, cfg.settle_steps)

    goal_state = truth.metric_state(lay, task.fields, task.goal_qpos)
    m = mt.compute_metrics(goal_state, start_state, E.final_metric_states(ecfg, us))
    valid_obj = task.fields["obj_valid"]
    out = {
        "success": m["success"], "fixed_strict": m["fixed_strict"],
        "misplaced": m["misplaced"], "energy_remaining": m["energy_remaining"],
        "start_energy": m["start_energy_total"], "end_energy": m["end_energy_total"],
        "steps_walkthrough": ws.steps, "steps_unshuffle": unshuffle_steps,
        "steps_rearrange": rearrange_steps, "aligned_frames": aligned.sum(),
        "coverage": _coverage(floor, task),
        "objects_seen_close": jnp.sum(valid_obj & (close <= params.epsilon_d))
        / jnp.maximum(valid_obj.sum(), 1),
        "objects_seen": jnp.sum(valid_obj & jnp.isfinite(close)) / jnp.maximum(valid_obj.sum(), 1),
        "entities_moved": moved.valid.sum(), "entities_protruding": prot.valid.sum(),
        "entities_dropped": moved.dropped + prot.dropped, "matches": matches,
        "picked": ex.picked, "placed": ex.placed, "opened": ex.opened,
        "overflow_moved": cloud.moved.overflow + cloud.moved.probe_overflow,
        "overflow_protruding": cloud.protruding.overflow + cloud.protruding.probe_overflow,
    }
    if not record:
        return out
    goal_c, _ = truth.object_poses(lay, task.goal_qpos)
    start_c, _ = truth.object_poses(lay, task.start_qpos)
    final_c, _ = truth.object_poses(lay, us.qpos)
    trace = {
        "walk": dict(walk_rec[3], pose=wp, rgb=wr, depth=wd), "unshuffle": unsh_rec,
        "rearrange": rearr_rec,
        "cloud": {"moved_xyz": cloud.moved.xyz, "moved_valid": cloud.moved.valid,
                  "protruding_xyz": cloud.protruding.xyz,
                  "protruding_valid": cloud.protruding.valid},
        "entities": {"moved_centroid": moved.centroid, "moved_valid": moved.valid,
                     "protruding_centroid": prot.centroid, "protruding_valid": prot.valid,
                     "match": r2c},
        "goals": {"pick": pick, "place": place, "valid": valid},
        "truth": {"goal_centre": goal_c, "start_centre": start_c, "final_centre": final_c,
                  "obj_valid": valid_obj, "room_rects": task.fields["room_rects"],
                  "reachable": task.fields["reachable"]},
        "final_map": {"observation_distance": ag.map.observation_distance,
                      "obstacle": ag.map.obstacle},
    }
    return out, trace


def run_walkthrough(cfg: EpisodeConfig, params: Params, task: E.Task, key):
    """The walkthrough stage alone (for exploration studies): ground-truth diagnostics."""
    ws, _, close, floor, _ = _walkthrough(cfg, params, task, key, "none")
    valid = task.fields["obj_valid"]
    seen = jnp.isfinite(close) & valid
    return {"objects_seen_close": jnp.sum(valid & (close <= params.epsilon_d)),
            "coverage": _coverage(floor, task),
            "mean_min_distance": jnp.sum(jnp.where(seen, close, 0.0)) / jnp.maximum(seen.sum(), 1),
            "objects": valid.sum(), "steps_walkthrough": ws.steps,
            "min_distance": jnp.where(valid, close, jnp.nan)}


@functools.lru_cache(maxsize=None)
def walkthrough_program(cfg: EpisodeConfig):
    return jax.jit(jax.vmap(functools.partial(run_walkthrough, cfg), in_axes=(None, 0, 0)))


@functools.lru_cache(maxsize=None)
def episode_program(cfg: EpisodeConfig):
    """jit(vmap(run_episode)) over rooms: (params, tasks, encoder_params, keys) -> dict."""
    fn = functools.partial(run_episode, cfg)
    return jax.jit(jax.vmap(fn, in_axes=(None, 0, None, 0)))


@functools.lru_cache(maxsize=None)
def record_program(cfg: EpisodeConfig):
    """jit(run_episode(record=True)) for one room: (params, task, encoder_params, key)."""
    return jax.jit(functools.partial(run_episode, cfg, record=True))


def with_param(params: Params, name: str, value) -> Params:
    p = params._asdict()
    p[name] = jnp.asarray(value).astype(jnp.asarray(p[name]).dtype)
    return Params(**p)


@functools.lru_cache(maxsize=None)
def sweep_program(cfg: EpisodeConfig, param: str):
    """One program over values x rooms: vmaps `run_episode` over one traced parameter too.

    (values, params, tasks, encoder_params, keys) -> dict of (V, B) arrays."""
    if param not in PARAM_NAMES:
        raise ValueError(f"unknown parameter {param!r}; allowed: {', '.join(PARAM_NAMES)}")

    def one(value, params, task, enc, key):
        return run_episode(cfg, with_param(params, param, value), task, enc, key)

    inner = jax.vmap(one, in_axes=(None, None, 0, None, 0))
    return jax.jit(jax.vmap(inner, in_axes=(0, None, None, None, None)))
