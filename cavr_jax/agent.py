"""The CAVR agent (CVPR 2024), one room, vmapped outside: one entry per phase.

- `walkthrough_step`: closer-aligned exploration of the goal room (`cavr_jax.exploration`);
  the agent keeps every walkthrough frame (depth, RGB, pose) in its own memory, every
  `frame_stride`-th pixel of it (`ExploreConfig.keep_frame`).
- `start_unshuffle` / `unshuffle_step`: the retrace of the recorded walkthrough poses
  (`cavr_jax.retrace`); at each unshuffle frame aligned with a walkthrough frame the two
  depth frames, both as kept, update the diff-cloud (`cavr_jax.changes`). The step reports which
  walkthrough frame it aligned to (`info["aligned_frame"]`, -1 for none).
- `plan`: entities of both diff-cloud parts (DBSCAN, PointNet++ embeddings), the
  maximum-weight matching, and the rearrangement goals: matched pairs first (pick at the
  protruding centroid, place at the moved one), then protruding entities left unmatched (an
  opened drawer or door shows up as protruding only).
- `rearrange_step`: the executor (`cavr_jax.executor`) works through the goals; `report`
  gives its per-goal counts.

An agent is a frozen dataclass of its static configuration with these methods (the
baselines in `cavr_jax.baselines` have the same shape, `cavr_jax.registry` names them);
its state is a pytree of fixed-shape arrays; thresholds are traced (`AgentParams`), so a
sweep is a `vmap`. Observations are `envs.env.Observation`-like (attributes `rgb`, `depth`,
`pose`, `action_success`, `holding`); this package never imports `envs`.

Memory of the walkthrough frames: `T_w * (H / k) * (W / k) * (4 + 3) + 20 T_w` bytes
(float32 depth, uint8 RGB, pose), `T_w = walk budget + 1`, `k = frame_stride`
(`walk_frames_bytes`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp
from jax import Array

from cavr_jax import changes, entities, executor, exploration, features, retrace
from cavr_jax.features import DEFAULT_FEATURES, FeatureConfig
from cavr_jax.matching import METHODS, MODES
from cavr_jax.navigation import AgentState, ExploreConfig, init_agent_state

WALK_POLICIES = ("closer-aligned", "coverage")


class AgentParams(NamedTuple):
    """Traced agent parameters (a sweep vmaps over any of them)."""

    epsilon_d: Array  # m, the walkthrough's closeness threshold
    change_threshold: Array  # m, depth change that puts a pixel into the diff-cloud
    dbscan_eps: Array  # m, DBSCAN radius
    dbscan_min_samples: Array  # DBSCAN core-point count
    min_weight: Array  # matching: pairs below this weight stay unmatched
    match_weights: Array  # index into cavr_jax.matching.MODES: uniform, visual, geometric, both


def default_params() -> AgentParams:
    return AgentParams(jnp.float32(1.5), jnp.float32(0.05), jnp.float32(0.1), jnp.int32(3),
                       jnp.float32(-jnp.inf), jnp.int32(MODES.index("both")))


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Static configuration of the agent (shapes, capacities, solver)."""

    explore: ExploreConfig = dataclasses.field(default_factory=ExploreConfig)
    diff: changes.DiffCloudConfig = dataclasses.field(default_factory=changes.DiffCloudConfig)
    max_entities: int = 8
    max_goals: int = 6
    match_method: str = "hungarian"
    use_encoder: bool = True
    features: FeatureConfig = DEFAULT_FEATURES  # the per-pixel visual feature (v)

    def __post_init__(self):
        if self.match_method not in METHODS:
            raise ValueError(f"match_method must be one of {', '.join(METHODS)}, got "
                             f"'{self.match_method}'")


class WalkFrames(NamedTuple):
    """The agent's memory of its walkthrough: frame `t` at row `t` (T_w rows)."""

    depth: Array  # (T_w, H / k, W / k) float32, k = ExploreConfig.frame_stride
    rgb: Array  # (T_w, H / k, W / k, 3) uint8
    pose: Array  # (T_w, 5) float32


def walk_frames_bytes(x: ExploreConfig) -> int:
    """Bytes of the walkthrough frames the agent keeps (`WalkFrames`) under config `x`."""
    k = x.kept_intr
    return x.walk_capacity * (k.height * k.width * (4 + 3) + 5 * 4)


class Models(NamedTuple):
    """The learned parts an agent may be handed, each None where unused: the PointNet++
    encoder's parameters (`geometric`), the learned visual extractor (`visual`: a
    `cavr_jax.visual_encoder.VisualParams`, used when `AgentConfig.features` is of kind
    "learned_cnn") and the semantic search network (`semantic`:
    `cavr_jax.semantic.SemanticParams`, used by the semantic walkthrough)."""

    geometric: Any = None
    visual: Any = None
    semantic: Any = None


def as_models(models) -> Models:
    """`models` as a `Models`: a bare parameter tree (or None) is the geometric encoder's."""
    return models if isinstance(models, Models) else Models(geometric=models)


class PlanInputs(NamedTuple):
    """What the episode hands the agent at planning time, as the agent's registry entry asks:
    the encoder's parameters (`encoder`), a label function (`labels`: `(centroid (E, 3),
    valid (E,), part) -> (E,) int32`, -1 for none; part 0 = moved, 1 = protruding) and the
    true changes (`truth`: `(pick (K, 3), place (K, 3), valid (K,))`)."""

    encoder_params: Any = None
    labels: Callable | None = None
    truth_goals: tuple | None = None


class CAVRState(NamedTuple):
    nav: AgentState  # maps, lattice, recorded poses, retrace alignment
    frames: WalkFrames
    cloud: changes.DiffCloud
    exec: executor.ExecState


@dataclasses.dataclass(frozen=True)
class CAVRAgent:
    """The CAVR agent; `walk_policy` "coverage" gives the paper's exploration ablation."""

    cfg: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    walk_policy: str = "closer-aligned"

    def __post_init__(self):
        if self.walk_policy not in WALK_POLICIES:
            raise ValueError(f"walk_policy must be one of {', '.join(WALK_POLICIES)}, got "
                             f"'{self.walk_policy}'")

    # -- state -------------------------------------------------------------------------------
    def init(self, key: Array) -> CAVRState:
        """Fresh state; `key` a legacy (2,) uint32 key (the coverage policy draws from it)."""
        x = self.cfg.explore
        t, h, w = x.walk_capacity, x.kept_intr.height, x.kept_intr.width
        frames = WalkFrames(jnp.zeros((t, h, w), jnp.float32), jnp.zeros((t, h, w, 3), jnp.uint8),
                            jnp.zeros((t, 5), jnp.float32))
        k = self.cfg.max_goals
        zeros = jnp.zeros((k, 3), jnp.float32)
        return CAVRState(init_agent_state(x, key), frames, changes.empty_diff_cloud(self.cfg.diff),
                         executor.init_exec_state(zeros, zeros, jnp.zeros(k, bool), x))

    # -- walkthrough -------------------------------------------------------------------------
    def walkthrough_step(self, state: CAVRState, obs, params: AgentParams, budget=None,
                         models: Models = Models()):
        """One walkthrough step: remember the frame, choose the next action.

        `budget`: the task's walkthrough step budget (capped at the static one); `models`:
        the learned parts (the semantic walkthrough reads `models.semantic`).
        Returns `(state, action_id, info)`; `info` holds the maps (for figures)."""
        nav = state.nav
        t = jnp.minimum(nav.step, state.frames.pose.shape[0] - 1)
        keep = ~nav.done  # a room that emitted DONE keeps its frames
        fr = state.frames
        x = self.cfg.explore
        frames = WalkFrames(
            fr.depth.at[t].set(jnp.where(keep, x.keep_frame(obs.depth), fr.depth[t])),
            fr.rgb.at[t].set(jnp.where(keep, x.keep_frame(obs.rgb), fr.rgb[t])),
            fr.pose.at[t].set(jnp.where(keep, obs.pose.astype(jnp.float32), fr.pose[t])))
        nav, action = self.walk(nav, obs, exploration.ExploreParams(params.epsilon_d, budget),
                                models)
        info = {"observation_distance": nav.map.observation_distance,
                "obstacle": nav.map.obstacle, "explored_free": nav.map.explored_free}
        return state._replace(nav=nav, frames=frames), action, info

    def walk(self, nav, obs, explore_params, models: Models):
        """The walkthrough policy's step: `(nav, action)`."""
        del models
        walk = exploration.coverage_step if self.walk_policy == "coverage" else \
            exploration.explore_step
        return walk(nav, obs, explore_params, self.cfg.explore)

    # -- unshuffle ---------------------------------------------------------------------------
    def start_unshuffle(self, state: CAVRState) -> CAVRState:
        """The unshuffle phase begins: the map and the recorded walkthrough are kept."""
        return state._replace(nav=retrace.start_retrace(state.nav, self.cfg.explore),
                              cloud=changes.empty_diff_cloud(self.cfg.diff))

    def unshuffle_step(self, state: CAVRState, obs, params: AgentParams,
                       models: Models = Models()):
        """One retrace step; the aligned frame pair updates the diff-cloud (the pixels'
        visual features from `AgentConfig.features`, with `models.visual` for a learned one).

        Returns `(state, action_id, info)`; `info["aligned_frame"]`: the walkthrough frame
        this observation was aligned with (-1: none)."""
        x = self.cfg.explore
        nav, action = retrace.retrace_step(state.nav, obs, x)
        k = nav.align[jnp.maximum(nav.u - 1, 0)]
        fr = state.frames
        kk = jnp.clip(k, 0, fr.depth.shape[0] - 1)
        cloud = changes.update_diff_cloud(
            # features of the aligned walkthrough frame, computed here rather than stored for
            # every frame: (T_w, H, W, F) float32 would be the largest buffer of the episode
            state.cloud, fr.depth[kk], self.features(fr.rgb[kk], models), fr.pose[kk],
            x.keep_frame(obs.depth), self.features(x.keep_frame(obs.rgb), models), obs.pose,
            k >= 0, x.kept_intr, params.change_threshold, self.cfg.diff)
        info = {"aligned_frame": k, "moved_count": cloud.moved.count,
                "protruding_count": cloud.protruding.count}
        return state._replace(nav=nav, cloud=cloud), action, info

    def features(self, rgb, models: Models):
        """Per-pixel visual features of one kept frame (H, W, F)."""
        return features.pixel_features(rgb, self.cfg.features, models.visual)

    # -- goals -------------------------------------------------------------------------------
    def entities(self, state: CAVRState, params: AgentParams, encoder_params=None):
        ent_cfg = entities.EntityConfig(max_entities=self.cfg.max_entities,
                                        use_encoder=self.cfg.use_encoder
                                        and encoder_params is not None)
        return entities.cloud_entities(state.cloud, params.dbscan_eps, params.dbscan_min_samples,
                                       ent_cfg, encoder_params)

    def goals(self, moved, prot, params: AgentParams, inputs: PlanInputs):
        """(pick, place, valid, matches, moved-to-protruding match) from the entities."""
        r2c = entities.match_entities(moved, prot, params.match_weights, self.cfg.match_method,
                                      params.min_weight, allowed=self.allowed(moved, prot, inputs))
        ok = (r2c >= 0) & moved.valid
        # Matched pairs first; then protruding entities left unmatched (an opened drawer or
        # door shows up as protruding only): the executor tries to pick them up and opens /
        # closes them when that fails.
        used = jnp.zeros(prot.valid.shape[0] + 1, bool).at[jnp.where(ok, r2c, -1)].set(True)
        lone = prot.valid & ~used[:-1]
        pick = jnp.concatenate([prot.centroid[jnp.maximum(r2c, 0)], prot.centroid])
        place = jnp.concatenate([moved.centroid, prot.centroid])
        valid = jnp.concatenate([ok, lone])
        order = jnp.argsort(~valid, stable=True)[: self.cfg.max_goals]
        return pick[order], place[order], valid[order], ok.sum(), r2c

    def allowed(self, moved, prot, inputs: PlanInputs):
        """Which (moved, protruding) pairs may match: all (None) for CAVR."""
        return None

    def plan(self, state: CAVRState, params: AgentParams, inputs: PlanInputs = PlanInputs()):
        """Entities, matching and the rearrangement goals. Returns `(state, info)`: `info`
        holds the planning diagnostics (counts) and the entities and goals (for figures)."""
        moved, prot = self.entities(state, params, inputs.encoder_params)
        pick, place, valid, matches, r2c = self.goals(moved, prot, params, inputs)
        # the executor's height map and sight cells come from the remembered walkthrough
        ex = executor.init_exec_state(pick, place, valid, self.cfg.explore,
                                      (state.frames.depth, state.frames.pose))
        c = state.cloud
        info = {"entities_moved": moved.valid.sum(), "entities_protruding": prot.valid.sum(),
                "entities_dropped": moved.dropped + prot.dropped, "matches": matches,
                "overflow_moved": c.moved.overflow + c.moved.probe_overflow,
                "overflow_protruding": c.protruding.overflow + c.protruding.probe_overflow,
                "figures": {"moved_centroid": moved.centroid, "moved_valid": moved.valid,
                            "protruding_centroid": prot.centroid, "protruding_valid": prot.valid,
                            "match": r2c, "pick": pick, "place": place, "valid": valid,
                            "moved_xyz": c.moved.xyz, "moved_points": c.moved.valid,
                            "protruding_xyz": c.protruding.xyz,
                            "protruding_points": c.protruding.valid}}
        return state._replace(exec=ex), info

    # -- rearrangement -----------------------------------------------------------------------
    def rearrange_step(self, state: CAVRState, obs, nav_budget):
        """One executor step. Returns `(state, action_id, point (3,), info)`."""
        nav, ex, action, point = executor.exec_step(state.nav, state.exec, obs, nav_budget,
                                                    self.cfg.explore)
        return state._replace(nav=nav, exec=ex), action, point, {"goal": ex.goal}

    def report(self, state: CAVRState) -> dict:
        """The executor's counts at the end of the episode (`cavr_jax.executor.report`)."""
        return executor.report(state.exec)

    def final_maps(self, state: CAVRState) -> dict:
        """The agent's maps (for figures)."""
        m = state.nav.map
        return {"observation_distance": m.observation_distance, "obstacle": m.obstacle}


__all__ = ["AgentConfig", "AgentParams", "CAVRAgent", "CAVRState", "Models", "PlanInputs",
           "WalkFrames", "as_models", "default_params"]
