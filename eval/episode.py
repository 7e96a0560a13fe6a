"""The whole episode as one jit-compiled program: the loop of env steps and agent steps.

Walkthrough, unshuffle retrace, planning, rearrangement, settling and the RoomR metrics, for
one room (vmapped over rooms outside). Stages are `lax.scan`s of fixed length, so every room
of a batch stays in lockstep; a room that is done idles under a mask. The agent (any entry of
`cavr_jax.registry`) sees only observations; this module keeps the ground-truth diagnostics
(objects seen, floor covered), hands the agent what its registry entry needs (true changes,
category labels) and computes the metrics. It never reads the agent's state. Families:
`roomr` (one room) and `mrmir` (apartments; the walkthrough budget is the task's, capped at
`walk_steps`).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cavr_jax import agent as AG
from cavr_jax import changes, executor, features, visual_encoder
from cavr_jax.geometry import Intrinsics
from cavr_jax.mapping import MapConfig
from cavr_jax.matching import METHODS
from cavr_jax.matching import MODES as MATCH_MODES  # noqa: F401  (EP.MATCH_MODES)
from cavr_jax.navigation import ExploreConfig
from cavr_jax.planning import LatticeConfig
from cavr_jax.registry import AGENTS as AGENT_REGISTRY
from cavr_jax.registry import make_agent
from envs import env as E
from envs import metrics as mt
from envs import sensors
from envs import template as tp
from envs import truth
from envs.batching import per_room
from envs.camera import CameraConfig, backproject
from envs.navigation import LATTICE
from envs.objects import FAMILIES as SHAPE_FAMILIES
from envs.levels import LEVELS, template_family
from envs.observe import KERNELS as RENDER_KERNELS

AGENTS = tuple(AGENT_REGISTRY)
MAP_CELLS = {"roomr": 256, "mrmir": 512}  # 5 cm cells per side: 12.8 m and 25.6 m
CATEGORY_RADIUS = 0.5  # an entity takes the label of the nearest object within this (metres)
# The per-pixel visual feature of the diff-cloud: the HSV patch histogram, or the learned CNN
# (`cavr_jax.visual_encoder`, handed over as `Models.visual`); both 32-dimensional.
VISUAL_FEATURES = {"hsv": features.DEFAULT_FEATURES,
                   "learned": features.FeatureConfig(kind=visual_encoder.KIND)}


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static configuration of the episode program (shapes and stage lengths)."""

    agent: str = "cavr"
    resolution: int = 32
    frame_stride: int = 1  # the agent keeps every k-th walkthrough pixel (ExploreConfig)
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
    level: str = "standard"  # of the dataset (`envs.levels`): which template its rooms fill
    render_capacity: tuple[int, ...] | None = None  # from the dataset (`for_dataset`)
    render_kernel: str = "scan"  # frame search: scan, pallas, pallas-shade (RENDER_KERNELS)
    visual_feature: str = "hsv"  # the diff-cloud's per-pixel feature (VISUAL_FEATURES)

    def __post_init__(self):
        for name, value, allowed in (("agent", self.agent, tuple(AGENT_REGISTRY)),
                                     ("visual_feature", self.visual_feature,
                                      tuple(VISUAL_FEATURES)),
                                     ("family", self.family, tuple(MAP_CELLS)),
                                     ("level", self.level, LEVELS),
                                     ("match_method", self.match_method, METHODS),
                                     ("render_kernel", self.render_kernel, RENDER_KERNELS)):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got '{value}'")
        if self.resolution < 8 or self.frame_stride < 1 or self.resolution % self.frame_stride \
                or self.resolution // self.frame_stride < 8:
            raise ValueError(f"resolution must be at least 8 and a multiple of frame_stride "
                             f"with at least 8 kept pixels a side, got resolution="
                             f"{self.resolution}, frame_stride={self.frame_stride}")

    @property
    def template(self) -> str:
        """The template family of the dataset's rooms (`envs.levels.template_family`)."""
        return template_family(self.family, self.level)

    def env(self) -> E.EnvConfig:
        return E.EnvConfig(self.template, CameraConfig(resolution=self.resolution),
                           render_capacity=self.render_capacity,
                           render_kernel=self.render_kernel)

    def for_dataset(self, arrays: dict) -> EpisodeConfig:
        """This config with the renderer's per-type candidate counts of the dataset's rooms
        (exact for every room of `arrays`; see `envs.observe.render_capacity`)."""
        from envs.observe import render_capacity

        cap = render_capacity(self.template, np.asarray(arrays["geom_rgba"]))
        return dataclasses.replace(self, render_capacity=cap)

    def layout(self):
        return tp.template_model(self.template)[1]

    def explore(self) -> ExploreConfig:
        # Lattice cell a <-> world 0.25 (a - 1): cell centres on the simulator's lattice.
        n = self.map_cells or MAP_CELLS[self.family]
        m = MapConfig(shape=(n, n), origin=(-0.275, -0.275))
        return ExploreConfig(
            map=m, lattice=LatticeConfig(), intr=Intrinsics(self.resolution, self.resolution),
            frame_stride=self.frame_stride, budget=self.walk_steps, retrace_budget=self.unshuffle_steps)

    def diff(self) -> changes.DiffCloudConfig:
        return changes.DiffCloudConfig(capacity=self.diff_capacity,
                                       feat_dim=VISUAL_FEATURES[self.visual_feature].dim)

    def agent_config(self) -> AG.AgentConfig:
        # the agent computes embeddings only when it is also given the encoder's parameters
        return AG.AgentConfig(explore=self.explore(), diff=self.diff(),
                              max_entities=self.max_entities, max_goals=self.max_goals,
                              match_method=self.match_method, use_encoder=self.use_encoder,
                              features=VISUAL_FEATURES[self.visual_feature])

    def make_agent(self):
        """The agent of `cavr_jax.registry` this config names, built for it."""
        return make_agent(self.agent, self.agent_config())

    def needs(self) -> tuple[str, ...]:
        """What the agent's registry entry asks the episode to hand over (with "visual" when
        the learned visual feature is chosen and the agent builds a diff-cloud)."""
        needs = AGENT_REGISTRY[self.agent].needs
        if self.visual_feature == "learned" and not getattr(self.make_agent(), "passive", False):
            needs = needs + ("visual",)
        return needs


class Params(NamedTuple):
    """Traced parameters of an episode (a sweep vmaps over any of them): the agent's
    (`cavr_jax.agent.AgentParams`, same names and order) and the episode's own."""

    epsilon_d: jax.Array
    change_threshold: jax.Array
    dbscan_eps: jax.Array
    dbscan_min_samples: jax.Array
    min_weight: jax.Array
    label_noise: jax.Array  # category baseline: probability that a label is replaced at random
    match_weights: jax.Array  # index into cavr_jax.matching.MODES: uniform, visual, geometric, both
    # sensor and actuation noise (`envs.sensors`; zero: the exact sensor)
    depth_noise: jax.Array  # scale of the structured-light depth model (1: a Kinect v1)
    depth_dropout: jax.Array  # probability that a grazing or edge pixel is missing
    rgb_noise: jax.Array  # per-pixel colour noise, a fraction of 255
    exposure_change: jax.Array  # log-gain spread between walkthrough and unshuffle
    pose_drift: jax.Array  # m per step of the pose reading's random walk
    heading_drift: jax.Array  # degrees per step of the heading reading's random walk
    move_noise: jax.Array  # m: where a move lands off its lattice cell

    def agent(self) -> AG.AgentParams:
        return AG.AgentParams(**{k: getattr(self, k) for k in AG.AgentParams._fields})

    def noise(self) -> sensors.SensorNoise:
        return sensors.SensorNoise(*(getattr(self, k) for k in sensors.NOISE_NAMES))


def never_acts(agent: str) -> bool:
    """Whether the registered agent `agent` declares it never acts (`passive`, the `null`
    agent): its episode has no stages."""
    return agent in AGENTS and bool(getattr(EpisodeConfig(agent=agent).make_agent(), "passive",
                                            False))


def default_params() -> Params:
    return Params(label_noise=jnp.float32(0.0), **AG.default_params()._asdict(),
                  **sensors.no_noise()._asdict())


PARAM_NAMES = Params._fields
INT_PARAMS = ("dbscan_min_samples", "match_weights")


class NoiseKeys(NamedTuple):
    """Per-stage keys of the noise draws (from the episode key and `sensors.NOISE_SALT`, so
    every other draw of the episode is what it is without noise) and the unshuffle stage's
    colour gain."""

    walk: jax.Array
    unshuffle: jax.Array
    rearrange: jax.Array
    gain: jax.Array  # (3,)


def noise_keys(params: Params, key) -> NoiseKeys:
    kw, ku, kr, kg = jax.random.split(jax.random.fold_in(key, sensors.NOISE_SALT), 4)
    return NoiseKeys(kw, ku, kr, sensors.exposure(kg, params.noise()))


def _sense(cfg: EpisodeConfig, params: Params, key, t, obs, gain, drift, active):
    """(the agent's noisy observation, the drift after this step, the move's landing offset)
    for step `t` of a stage."""
    noise = params.noise()
    k_obs, k_drift, k_move = jax.random.split(jax.random.fold_in(key, t), 3)
    seen = sensors.observe(k_obs, obs, gain, drift, noise, cfg.env().camera, LATTICE)
    drift = jnp.where(active, sensors.drift_step(k_drift, drift, noise), drift)
    return seen, drift, sensors.move_offset(k_move, noise)


def _models_arg(method, models: AG.Models) -> dict:
    """`{"models": models}` for an agent step that takes the learned parts (a `models`
    parameter, docs/AGENTS.md), else nothing: agents written without it keep working."""
    return {"models": models} if "models" in inspect.signature(method).parameters else {}


def _walkthrough_truth(close, seen, obs, sim, cfg: EpisodeConfig):
    """Ground-truth walkthrough diagnostics of one frame (its pixels back-projected once).

    `close`: per-object minimum horizontal distance from which a pixel of it has been seen;
    `seen`: the 0.25 m lattice cells in which a floor point has been seen."""
    lay = cfg.layout()
    gid = sim.geom_id.reshape(-1)
    pts = backproject(obs.depth, obs.pose, cfg.env().camera).reshape(-1, 3)
    geom_obj = jnp.asarray(E.geom_object_slots(cfg.template))
    slot = jnp.where(gid >= 0, geom_obj[jnp.maximum(gid, 0)], -1)
    d = jnp.linalg.norm(pts[:, :2] - obs.pose[:2], axis=-1)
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
    xs, _ = E.kinematics(cfg.env(), task.fields, task.start_qpos)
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


def plan_inputs(cfg: EpisodeConfig, params: Params, task: E.Task, models: AG.Models, key):
    """What the agent's registry entry needs at planning time (`cavr_jax.agent.PlanInputs`)."""
    needs = cfg.needs()
    keys = jax.random.split(key)
    qpos = (task.goal_qpos, task.start_qpos)  # moved entities: goal; protruding: start

    def labels(centroid, valid, part):
        return category_labels(cfg, task, centroid, valid, qpos[part], params.label_noise,
                               keys[part])

    return AG.PlanInputs(models.geometric if "encoder" in needs else None,
                         labels if "labels" in needs else None,
                         _oracle_goals(cfg, task) if "truth" in needs else None)


def walkthrough_stage(cfg: EpisodeConfig, agent, params: Params, task: E.Task, key,
                      record: bool, noise_key=None, models: AG.Models = AG.Models()):
    """The walkthrough stage: (final env state, agent state, closest distance per object,
    floor cells seen, per-step records (with `record`, static: frames and maps; a function:
    `record(info)` of the agent's step info; else None)).
    The ground-truth diagnostics see the exact frames, the agent its noisy ones (`noise_key`:
    the stage's noise key, default from `key`)."""
    ecfg = cfg.env()
    zero3 = jnp.zeros(3, jnp.float32)
    ap = params.agent()
    budget = task.fields["explore_budget"]
    nk = noise_keys(params, key).walk if noise_key is None else noise_key
    ones = jnp.ones(3, jnp.float32)

    def body(carry, t):
        ws, ag, close, floor, drift = carry
        ws = E.observed(ecfg, ws)  # the one render of the body (reset and step leave it)
        close, floor = _walkthrough_truth(close, floor, ws.obs, ws.sim, cfg)
        obs, drift, offset = _sense(cfg, params, nk, t, ws.obs, ones, drift, ~ws.done)
        ag, a, info = agent.walkthrough_step(ag, obs, ap, budget, **_models_arg(
            agent.walkthrough_step, models))
        rec = None
        if callable(record):
            rec = record(info)
        elif record:
            rec = {"depth": obs.depth, "rgb": obs.rgb, "pose": obs.pose, "action": a,
                   "done": ws.done, **info}
        return (E.step(ecfg, ws, a, zero3, interactions=False, observe_now=False,
                       move_offset=offset), ag, close, floor, drift), rec

    init = (E.reset(ecfg, task, E.WALKTHROUGH, observe_now=False), agent.init(key),
            jnp.full(cfg.layout().cap.objects, jnp.inf),
            jnp.zeros(task.fields["reachable"].shape, bool), zero3)
    init = per_room(init, key)
    (ws, ag, close, floor, _), rec = jax.lax.scan(body, init, jnp.arange(cfg.walk_steps + 1))
    return ws, ag, close, floor, rec


def _roomr_metrics(m: dict) -> dict:
    """The episode's RoomR result keys from `envs.metrics.compute_metrics`'s output."""
    return {"success": m["success"], "fixed_strict": m["fixed_strict"],
            "misplaced": m["misplaced"], "energy_remaining": m["energy_remaining"],
            "start_energy": m["start_energy_total"], "end_energy": m["end_energy_total"]}


def walkthrough_report(params: Params, task: E.Task, steps, close, floor) -> dict:
    """The walkthrough's part of the episode's output: its steps, the reachable floor seen
    (`coverage`) and the objects seen at all and from within `epsilon_d` (fractions)."""
    valid_obj = task.fields["obj_valid"]
    return {"steps_walkthrough": steps, "coverage": _coverage(floor, task),
            "objects_seen_close": jnp.sum(valid_obj & (close <= params.epsilon_d))
            / jnp.maximum(valid_obj.sum(), 1),
            "objects_seen": jnp.sum(valid_obj & jnp.isfinite(close))
            / jnp.maximum(valid_obj.sum(), 1)}


def final_report(agent, m: dict, ag) -> dict:
    """The episode's output from the settled room's metrics `m` and the final agent state."""
    return {**_roomr_metrics(m), **executor.empty_report(), **agent.report(ag)}


def _passive_episode(cfg: EpisodeConfig, agent, params: AG.AgentParams, task: E.Task, key):
    """The episode of an agent that declares it never acts (`passive`, the `null` agent):
    the room ends as shuffled, so its stages are not run (steps, coverage and objects seen
    are 0); the metrics are those of the shuffled start state."""
    lay = cfg.layout()
    goal_state = truth.metric_state(lay, task.fields, task.goal_qpos)
    start_state = truth.metric_state(lay, task.fields, task.start_qpos)
    m = mt.compute_metrics(goal_state, start_state, start_state)
    state = agent.init(key)
    _, plan = agent.plan(state, params, AG.PlanInputs())
    zero, none = jnp.int32(0), jnp.float32(0.0)
    return {**_roomr_metrics(m), "steps_walkthrough": zero, "steps_unshuffle": zero, "steps_rearrange": zero,
            "aligned_frames": zero, "coverage": none, "objects_seen_close": none,
            "objects_seen": none, **plan, **executor.empty_report(), **agent.report(state)}


def unshuffle_stage(cfg: EpisodeConfig, agent, params: Params, task: E.Task, ag, nk: NoiseKeys,
                    key, record: bool = False, models: AG.Models = AG.Models()):
    """The unshuffle stage from the walkthrough's agent state `ag`: (env state, agent state,
    odometry drift, the shuffled start's metric state, per-step records: with `record`
    (static) a dict for figures, else the aligned-frame flags)."""
    ecfg = cfg.env()
    ap = params.agent()
    zero3 = jnp.zeros(3, jnp.float32)

    def unsh_body(carry, t):
        us, ag, drift = carry
        us = E.observed(ecfg, us)
        obs, drift, offset = _sense(cfg, params, nk.unshuffle, t, us.obs, nk.gain, drift,
                                    ~us.done)
        ag, a, info = agent.unshuffle_step(ag, obs, ap, **_models_arg(agent.unshuffle_step,
                                                                      models))
        aligned = info["aligned_frame"] >= 0
        rec = aligned
        if record:
            rec = {"aligned": aligned, "frame": info["aligned_frame"], "pose": obs.pose,
                   "rgb": obs.rgb, "moved_count": info["moved_count"],
                   "protruding_count": info["protruding_count"], "done": us.done}
        return (E.step(ecfg, us, a, zero3, interactions=False, observe_now=False,
                       move_offset=offset), ag, drift), rec

    us = E.reset(ecfg, task, E.UNSHUFFLE, observe_now=False)
    start_state = E.final_metric_states(ecfg, us)
    ag = agent.start_unshuffle(ag)
    (us, ag, drift), unsh_rec = jax.lax.scan(unsh_body, per_room((us, ag, zero3), key),
                                             jnp.arange(cfg.unshuffle_steps + 1))
    return us, ag, drift, start_state, unsh_rec


def rearrange_stage(cfg: EpisodeConfig, agent, params: Params, task: E.Task, us, ag, drift,
                    nk: NoiseKeys, key, record: bool = False):
    """The rearrangement stage (the executor) from the unshuffle's end state `us` and the
    planned agent state `ag`: (env state before settling, agent state, per-step records with
    `record` (static), else None)."""
    ecfg = cfg.env()
    nav_budget = task.fields["nav_budget"]  # per-object navigation budget of the task
    us = us.replace(done=jnp.bool_(False), steps=jnp.int32(0))

    def rearr_body(carry, t):
        us, ag, drift = carry
        us = E.observed(ecfg, us)
        obs, drift, offset = _sense(cfg, params, nk.rearrange, t, us.obs, nk.gain, drift,
                                    ~us.done)
        ag, a, pt, info = agent.rearrange_step(ag, obs, nav_budget)
        rec = None
        if record:
            rec = {"pose": obs.pose, "rgb": obs.rgb, "action": a, "point": pt,
                   "held": us.held,
                   "done": us.done, **info}
        return (E.step(ecfg, us, a, pt, observe_now=False, move_offset=offset), ag, drift), rec

    (us, ag, _), rearr_rec = jax.lax.scan(rearr_body, per_room((us, ag, drift), key),
                                          jnp.arange(cfg.rearrange_steps))
    return us, ag, rearr_rec


def settle_stage(cfg: EpisodeConfig, task: E.Task, us, start_state):
    """The end of the episode: the rearranged room settled under physics, and its RoomR
    metrics against the goal (`envs.metrics.compute_metrics`, from the shuffled start's
    metric state `start_state`): (settled env state, metrics)."""
    ecfg = cfg.env()
    us = E.settle_state(ecfg, us, cfg.settle_steps)
    goal_state = truth.metric_state(cfg.layout(), task.fields, task.goal_qpos)
    return us, mt.compute_metrics(goal_state, start_state, E.final_metric_states(ecfg, us))


def run_episode(cfg: EpisodeConfig, params: Params, task: E.Task, models, key,
                record: bool = False):
    """One episode of one room. `models`: the learned parts (`cavr_jax.agent.Models`; a bare
    parameter tree is the geometric encoder's). Returns a dict of metrics and diagnostics
    (scalars, the keys of `eval.results`); with `record` (static) also a dict of per-step
    records for figures (`eval.jobs.visualize`)."""
    models = AG.as_models(models)
    agent = cfg.make_agent()
    ap = params.agent()
    if getattr(agent, "passive", False) and not record:
        return _passive_episode(cfg, agent, ap, task, key)
    lay = cfg.layout()
    key_walk, key_label = jax.random.split(key)
    nk = noise_keys(params, key)
    ws, ag, close, floor, walk_rec = walkthrough_stage(cfg, agent, params, task, key_walk,
                                                       record, nk.walk, models)

    us, ag, drift, start_state, unsh_rec = unshuffle_stage(cfg, agent, params, task, ag, nk,
                                                           key, record, models)
    aligned = unsh_rec["aligned"] if record else unsh_rec
    unshuffle_steps = us.steps

    ag, plan = agent.plan(ag, ap, plan_inputs(cfg, params, task, models, key_label))
    us, ag, rearr_rec = rearrange_stage(cfg, agent, params, task, us, ag, drift, nk, key, record)
    rearrange_steps = us.steps
    us, m = settle_stage(cfg, task, us, start_state)
    valid_obj = task.fields["obj_valid"]
    out = {  # the order of `eval.chained.chain`'s (later keys win)
        **walkthrough_report(params, task, ws.steps, close, floor),
        "steps_unshuffle": unshuffle_steps, "aligned_frames": aligned.sum(),
        **{k: v for k, v in plan.items() if k != "figures"},
        "steps_rearrange": rearrange_steps, **final_report(agent, m, ag),
    }
    if not record:
        return out
    goal_c, _ = truth.object_poses(lay, task.goal_qpos)
    start_c, _ = truth.object_poses(lay, task.start_qpos)
    final_c, _ = truth.object_poses(lay, us.qpos)
    fig = plan["figures"]
    trace = {
        "walk": walk_rec, "unshuffle": unsh_rec, "rearrange": rearr_rec,
        "cloud": {"moved_xyz": fig["moved_xyz"], "moved_valid": fig["moved_points"],
                  "protruding_xyz": fig["protruding_xyz"],
                  "protruding_valid": fig["protruding_points"]},
        "entities": {k: fig[k] for k in ("moved_centroid", "moved_valid", "protruding_centroid",
                                         "protruding_valid", "match")},
        "goals": {k: fig[k] for k in ("pick", "place", "valid")},
        "truth": {"goal_centre": goal_c, "start_centre": start_c, "final_centre": final_c,
                  "obj_valid": valid_obj, "room_rects": task.fields["room_rects"],
                  "reachable": task.fields["reachable"]},
        "final_map": agent.final_maps(ag),
    }
    return out, trace


def run_walkthrough(cfg: EpisodeConfig, params: Params, task: E.Task, key, models=None):
    """The walkthrough stage alone (for exploration studies): ground-truth diagnostics."""
    agent = cfg.make_agent()
    ws, _, close, floor, _ = walkthrough_stage(cfg, agent, params, task, key, False,
                                               models=AG.as_models(models))
    valid = task.fields["obj_valid"]
    seen = jnp.isfinite(close) & valid
    return {"objects_seen_close": jnp.sum(valid & (close <= params.epsilon_d)),
            "coverage": _coverage(floor, task),
            "mean_min_distance": jnp.sum(jnp.where(seen, close, 0.0)) / jnp.maximum(seen.sum(), 1),
            "objects": valid.sum(), "steps_walkthrough": ws.steps,
            "min_distance": jnp.where(valid, close, jnp.nan)}


def walkthrough_records(cfg: EpisodeConfig, params: Params, task: E.Task, key, record_fn,
                        models=None):
    """`record_fn(info)` at every walkthrough step (`info`: the agent's step info, e.g. its
    maps), stacked over the `walk_steps + 1` steps (for training on walkthroughs)."""
    agent = cfg.make_agent()
    return walkthrough_stage(cfg, agent, params, task, key, record_fn,
                             models=AG.as_models(models))[4]


@functools.lru_cache(maxsize=None)
def walkthrough_program(cfg: EpisodeConfig):
    """jit(vmap(run_walkthrough)) over rooms: (params, tasks, keys[, models]) -> dict."""
    def program(params, tasks, keys, models=None):
        return jax.vmap(functools.partial(run_walkthrough, cfg, models=models),
                        in_axes=(None, 0, 0))(params, tasks, keys)

    return jax.jit(program)


@functools.lru_cache(maxsize=None)
def episode_program(cfg: EpisodeConfig):
    """jit(vmap(run_episode)) over rooms: (params, tasks, models, keys) -> dict."""
    fn = functools.partial(run_episode, cfg)
    return jax.jit(jax.vmap(fn, in_axes=(None, 0, None, 0)))


@functools.lru_cache(maxsize=None)
def record_program(cfg: EpisodeConfig):
    """jit(run_episode(record=True)) for one room: (params, task, models, key)."""
    return jax.jit(functools.partial(run_episode, cfg, record=True))


def with_param(params: Params, name: str, value) -> Params:
    p = params._asdict()
    p[name] = jnp.asarray(value).astype(jnp.asarray(p[name]).dtype)
    return Params(**p)


def sweep_points(params: Params, param: str, values) -> Params:
    """`params` at each of `values` of `param`: a Params whose every field has a leading axis
    of len(values) (the input of `sweep_program`)."""
    if param not in PARAM_NAMES:
        raise ValueError(f"unknown parameter {param!r}; allowed: {', '.join(PARAM_NAMES)}")
    v = len(values)
    p = {k: jnp.broadcast_to(jnp.asarray(x), (v,) + jnp.shape(x)) for k, x in
         params._asdict().items()}
    p[param] = jnp.asarray(values).astype(jnp.asarray(getattr(params, param)).dtype)
    return Params(**p)


@functools.lru_cache(maxsize=None)
def sweep_program(cfg: EpisodeConfig):
    """One program over parameter points x rooms: vmaps `run_episode` over a Params with a
    leading axis (`sweep_points`) too. Every parameter is traced, so a sweep of any of them
    with the same number of values is the same compiled program.

    (points, tasks, models, keys) -> dict of (V, B) arrays."""
    inner = jax.vmap(functools.partial(run_episode, cfg), in_axes=(None, 0, None, 0))
    return jax.jit(jax.vmap(inner, in_axes=(0, None, None, None)))
