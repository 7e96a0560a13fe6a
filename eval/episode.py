"""The whole episode as one jit-compiled program: walkthrough, unshuffle retrace, matching,
rearrangement, settling and the RoomR metrics, for one room (vmapped over rooms outside).

Stages are `lax.scan`s of fixed length, so every room of a batch stays in lockstep; a room that
is done idles under a mask. Agents: `cavr` (closer-aligned-retrace walkthrough, diff-cloud,
entities, matching), `coverage` (the same with the coverage walkthrough), `oracle` (true
changes handed to the same executor: the executor's ceiling).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cavr_jax import changes, entities, executor, exploration, features
from cavr_jax.geometry import Intrinsics
from cavr_jax.mapping import MapConfig
from cavr_jax.planning import LatticeConfig
from envs import env as E
from envs import metrics as mt
from envs import template as tp
from envs import truth
from envs.camera import CameraConfig, backproject

AGENTS = ("cavr", "coverage", "oracle")


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static configuration of the episode program (shapes and stage lengths)."""

    agent: str = "cavr"
    resolution: int = 32
    walk_steps: int = 300
    unshuffle_steps: int = 300
    rearrange_steps: int = 300
    max_goals: int = 6
    map_cells: int = 256  # per side, 5 cm cells
    diff_capacity: int = 2048
    max_entities: int = 8
    match_mode: str = "both"
    match_method: str = "hungarian"
    settle_steps: int = 100
    use_encoder: bool = True

    def env(self) -> E.EnvConfig:
        return E.EnvConfig("roomr", CameraConfig(resolution=self.resolution))

    def explore(self) -> exploration.ExploreConfig:
        # Lattice cell a <-> world 0.25 (a - 1): cell centres on the simulator's lattice.
        m = MapConfig(shape=(self.map_cells, self.map_cells), origin=(-0.275, -0.275))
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


def default_params() -> Params:
    return Params(jnp.float32(1.5), jnp.float32(0.05), jnp.float32(0.1), jnp.int32(3),
                  jnp.float32(-jnp.inf))


PARAM_NAMES = Params._fields


def _object_close(close, obs, state: E.State, cfg: EpisodeConfig):
    """Per-object minimum horizontal distance from which a pixel of it has been seen."""
    lay = tp.template_model("roomr")[1]
    geom_obj = jnp.asarray(E._static("roomr")["geom_obj"])
    gid = obs["_geom_id"].reshape(-1)
    slot = jnp.where(gid >= 0, geom_obj[jnp.maximum(gid, 0)], -1)
    pts = backproject(obs["depth"], obs["pose"], cfg.env().camera).reshape(-1, 3)
    d = jnp.linalg.norm(pts[:, :2] - obs["pose"][:2], axis=-1)
    n = lay.cap.objects
    return close.at[jnp.where(slot >= 0, slot, n)].min(d, mode="drop")


def _floor_seen(seen, obs, task: E.Task, cfg: EpisodeConfig):
    """Marks the 0.25 m lattice cells in which a floor point has been seen (ground truth)."""
    lay = tp.template_model("roomr")[1]
    gid = obs["_geom_id"].reshape(-1)
    pts = backproject(obs["depth"], obs["pose"], cfg.env().camera).reshape(-1, 3)
    ij = jnp.round(pts[:, :2] / 0.25).astype(jnp.int32)
    n = seen.shape[0]
    ok = (gid == lay.floor) & (ij >= 0).all(-1) & (ij < n).all(-1)
    ij = jnp.where(ok[:, None], ij, n)
    return seen.at[ij[:, 0], ij[:, 1]].set(True, mode="drop")


def _coverage(seen, task: E.Task):
    reach = task.fields["reachable"]
    return jnp.sum(seen & reach) / jnp.maximum(reach.sum(), 1)


def _oracle_goals(cfg: EpisodeConfig, task: E.Task):
    lay = tp.template_model("roomr")[1]
    start, _ = truth.object_poses(lay, task.start_qpos)
    goal, _ = truth.object_poses(lay, task.goal_qpos)
    moved = task.fields["obj_valid"] & (jnp.linalg.norm(start - goal, axis=-1) > 1e-3)
    xs, _ = E._kinematics(cfg.env(), task.fields, task.start_qpos)
    og = jnp.asarray(lay.openable_geoms)
    ochg = task.fields["open_valid"] & (jnp.abs(task.start_qpos[jnp.asarray(lay.openable_qpos)]
                                                - task.goal_qpos[jnp.asarray(lay.openable_qpos)])
                                        > 1e-6)
    pick = jnp.concatenate([start, xs[og]])
    place = jnp.concatenate([goal, xs[og]])
    valid = jnp.concatenate([moved, ochg])
    order = jnp.argsort(~valid, stable=True)[: cfg.max_goals]
    return pick[order], place[order], valid[order]


def run_episode(cfg: EpisodeConfig, params: Params, task: E.Task, encoder_params, key):
    """One episode of one room. Returns a dict of metrics and diagnostics (scalars)."""
    ecfg, xcfg, dcfg = cfg.env(), cfg.explore(), cfg.diff()
    zero3 = jnp.zeros(3, jnp.float32)
    n_obj = tp.template_model("roomr")[1].cap.objects
    xparams = exploration.ExploreParams(params.epsilon_d)
    walk_fn = exploration.coverage_step if cfg.agent == "coverage" else exploration.explore_step

    def walk_body(carry, _):
        ws, ag, close, floor = carry
        obs = ws.obs
        close = _object_close(close, obs, ws, cfg)
        floor = _floor_seen(floor, obs, task, cfg)
        ag, a = walk_fn(ag, E.agent_view(obs), xparams, xcfg)
        rec = (obs["depth"], obs["rgb"], obs["pose"])
        return (E.step(ecfg, ws, a, zero3), ag, close, floor), rec

    ws = E.reset(ecfg, task, E.WALKTHROUGH)
    ag = exploration.init_agent_state(xcfg, key)
    close0 = jnp.full(n_obj, jnp.inf)
    floor0 = jnp.zeros(task.fields["reachable"].shape, bool)
    (ws, ag, close, floor), (wd, wr, wp) = jax.lax.scan(walk_body, (ws, ag, close0, floor0),
                                                        None, length=cfg.walk_steps + 1)

    def unsh_body(carry, _):
        us, ag, cloud = carry
        obs = us.obs
        ag, a = exploration.retrace_step(ag, E.agent_view(obs), xcfg)
        k = ag.align[jnp.maximum(ag.u - 1, 0)]
        kk = jnp.clip(k, 0, wd.shape[0] - 1)
        cloud = changes.update_diff_cloud(
            cloud, wd[kk], features.pixel_features(wr[kk]), wp[kk], obs["depth"],
            features.pixel_features(obs["rgb"]), obs["pose"], k >= 0, xcfg.intr,
            params.change_threshold, dcfg)
        return (E.step(ecfg, us, a, zero3), ag, cloud), k >= 0

    us = E.reset(ecfg, task, E.UNSHUFFLE)
    start_state = E.final_metric_states(ecfg, us)
    ag = exploration.start_retrace(ag, xcfg)
    cloud = changes.empty_diff_cloud(dcfg)
    (us, ag, cloud), aligned = jax.lax.scan(unsh_body, (us, ag, cloud), None,
                                            length=cfg.unshuffle_steps + 1)
    unshuffle_steps = us.steps

    ent_cfg = entities.EntityConfig(max_entities=cfg.max_entities,
                                    use_encoder=cfg.use_encoder and encoder_params is not None)
    moved, prot = entities.cloud_entities(cloud, params.dbscan_eps, params.dbscan_min_samples,
                                          ent_cfg, encoder_params)
    if cfg.agent == "oracle":
        pick, place, valid = _oracle_goals(cfg, task)
        matches = valid.sum()
    else:
        r2c = entities.match_entities(moved, prot, cfg.match_mode, cfg.match_method,
                                      params.min_weight)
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
        ag, ex, a, pt = executor.exec_step(ag, ex, E.agent_view(us.obs), nav_budget, xcfg)
        return (E.step(ecfg, us, a, pt), ag, ex), None

    (us, ag, ex), _ = jax.lax.scan(rearr_body, (us, ag, ex), None, length=cfg.rearrange_steps)
    rearrange_steps = us.steps
    us = E.settle_state(ecfg, us, cfg.settle_steps)

    goal_state = truth.metric_state(tp.template_model("roomr")[1], task.fields, task.goal_qpos)
    m = mt.compute_metrics(goal_state, start_state, E.final_metric_states(ecfg, us))
    valid_obj = task.fields["obj_valid"]
    return {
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


def run_walkthrough(cfg: EpisodeConfig, params: Params, task: E.Task, key):
    """The walkthrough stage alone (for exploration studies): ground-truth diagnostics."""
    ecfg, xcfg = cfg.env(), cfg.explore()
    n_obj = tp.template_model("roomr")[1].cap.objects
    xparams = exploration.ExploreParams(params.epsilon_d)
    walk_fn = exploration.coverage_step if cfg.agent == "coverage" else exploration.explore_step

    def body(carry, _):
        ws, ag, close, floor = carry
        close = _object_close(close, ws.obs, ws, cfg)
        floor = _floor_seen(floor, ws.obs, task, cfg)
        ag, a = walk_fn(ag, E.agent_view(ws.obs), xparams, xcfg)
        return (E.step(ecfg, ws, a, jnp.zeros(3, jnp.float32)), ag, close, floor), None

    init = (E.reset(ecfg, task, E.WALKTHROUGH), exploration.init_agent_state(xcfg, key),
            jnp.full(n_obj, jnp.inf), jnp.zeros(task.fields["reachable"].shape, bool))
    (ws, ag, close, floor), _ = jax.lax.scan(body, init, None, length=cfg.walk_steps + 1)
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
def sweep_program(cfg: EpisodeConfig, param: str):
    """One program over values x rooms: vmaps `run_episode` over one traced parameter too."""
    idx = PARAM_NAMES.index(param)

    def one(value, params, task, enc, key):
        p = list(params)
        p[idx] = value.astype(np.asarray(p[idx]).dtype)
        return run_episode(cfg, Params(*p), task, enc, key)

    inner = jax.vmap(one, in_axes=(None, None, 0, None, 0))
    return jax.jit(jax.vmap(inner, in_axes=(0, None, None, None, None)))
