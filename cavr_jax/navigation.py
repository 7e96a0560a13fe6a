"""The agent's navigation kit, shared by its policies: state, configuration, perception.

`AgentState` and `ExploreConfig` are the walkthrough's, the retrace's and the executor's
(`cavr_jax.exploration`, `cavr_jax.retrace`, `cavr_jax.executor`); `perceive` folds a frame
into the maps, `nav_action` / `pitch_action` turn a goal into the next action, `idle` keeps a
room that emitted `DONE` idle. One room, vmapped outside; fixed shapes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from cavr_jax import actions as A
from cavr_jax.geometry import Intrinsics
from cavr_jax.mapping import MapConfig, MapState, init_map, update_map
from cavr_jax.planning import (
    UNREACHABLE,
    LatticeConfig,
    distance_to_goals,
    lattice_free_from_obstacles,
    lattice_shape,
    mark_blocked,
    next_action,
    world_to_lattice,
    yaw_to_heading,
)

LOOK_RAD = math.radians(A.LOOK_STEP_DEG)


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    """Static configuration (hashable; metres). See the module docstring for the rules.

    Attributes:
      map, lattice, intr: map grid, planning lattice, camera intrinsics.
      frame_stride: the walkthrough frames are kept every `frame_stride`-th pixel of each
        row and column (`keep_frame`; `kept_intr`); 1 keeps them whole.
      budget: walkthrough actions (T_w = budget + 1 frames); retrace_budget: T_u actions.
      num_iters: planner rounds (bounds the straight runs of a path).
      look_around: action ids of a sweep; walk_pitch_deg: a multiple of 30.
    """

    map: MapConfig = dataclasses.field(default_factory=MapConfig)
    lattice: LatticeConfig = dataclasses.field(default_factory=LatticeConfig)
    intr: Intrinsics = dataclasses.field(default_factory=Intrinsics)
    frame_stride: int = 1
    budget: int = 300
    retrace_budget: int = 300
    num_iters: int = 12
    look_around: tuple[int, ...] = (A.ROTATE_LEFT, A.ROTATE_LEFT, A.ROTATE_LEFT)
    walk_pitch_deg: float = -30.0
    max_view_radius: float = 3.0
    min_view_dist: float = 0.5
    view_half_angle_deg: float = 40.0
    score_bin: float = 0.5
    unseen_value: float = 100.0
    max_attempts: int = 2
    goal_patience: int = 60
    sweep_spacing: float = 1.0
    retrace_patience: int = 12
    coverage_wander: bool = False

    @property
    def lat_shape(self) -> tuple[int, int]:
        return lattice_shape(tuple(self.map.shape), self.lattice)

    @property
    def kept_intr(self) -> Intrinsics:
        """Intrinsics of the kept walkthrough frames (`keep_frame`)."""
        k = self.frame_stride
        return dataclasses.replace(self.intr, width=self.intr.width // k,
                                   height=self.intr.height // k)

    def keep_frame(self, image: Array) -> Array:
        """(H, W, ...) camera image -> (H / k, W / k, ...) kept image, k = `frame_stride`:
        pixel (i, j) is the camera's (k i + o, k j + o), o = (k - 1) // 2, the pixel
        nearest the block's centre (exact for odd k; half a camera pixel off for even k,
        the same offset in both phases' frames)."""
        k = self.frame_stride
        o = (k - 1) // 2
        return image if k == 1 else image[o::k, o::k]

    @property
    def walk_capacity(self) -> int:
        """T_w: recorded walkthrough frames."""
        return self.budget + 1

    @property
    def walk_pitch_idx(self) -> int:
        return round(self.walk_pitch_deg / A.LOOK_STEP_DEG)


class AgentState(NamedTuple):
    """Per-room exploration state (fixed shapes; L = lattice, T_w, T_u from the config).

    Attributes:
      map: ``MapState``; blocked: (Lx, Ly) bool cells where a move failed;
      attempts: (Lx, Ly) int8 waypoint frames each target block survived in view;
      step: frames seen; last_action: last emitted id (-1 none); done: ``DONE`` emitted;
      goal: (3,) int32 ``(a, b, heading)`` (heading -1: any); has_goal; goal_steps;
      look_idx: position in ``look_around`` (``len + 1``: not at a waypoint);
      last_sweep: (2,) int32 lattice position of the last look-around;
      traj: (T_w, 5) float32 walkthrough poses, frame ``t`` at row ``t``; traj_len;
      key: (2,) uint32 PRNG key (coverage); ptr: next walkthrough frame to retrace;
      ptr_steps: steps spent on it; u: unshuffle frames seen; align: (T_u + 1,) int32.
    """

    map: MapState
    blocked: Array
    attempts: Array
    step: Array
    last_action: Array
    done: Array
    goal: Array
    has_goal: Array
    goal_steps: Array
    look_idx: Array
    last_sweep: Array
    traj: Array
    traj_len: Array
    key: Array
    ptr: Array
    ptr_steps: Array
    u: Array
    align: Array


def init_agent_state(cfg: ExploreConfig, key: Array) -> AgentState:
    """Fresh walkthrough state; ``key`` a legacy (2,) uint32 key (``jax.random.PRNGKey``)."""
    lat = cfg.lat_shape
    i32 = jnp.int32
    return AgentState(
        map=init_map(cfg.map),
        blocked=jnp.zeros(lat, jnp.bool_),
        attempts=jnp.zeros(lat, jnp.int8),
        step=i32(0),
        last_action=i32(-1),
        done=jnp.bool_(False),
        goal=jnp.zeros(3, jnp.int32),
        has_goal=jnp.bool_(False),
        goal_steps=i32(0),
        look_idx=i32(0),
        last_sweep=jnp.full(2, -10_000, jnp.int32),
        traj=jnp.zeros((cfg.walk_capacity, 5), jnp.float32),
        traj_len=i32(0),
        key=jnp.asarray(key, jnp.uint32).reshape(2),
        ptr=i32(0),
        ptr_steps=i32(0),
        u=i32(0),
        align=jnp.full(cfg.retrace_budget + 1, -1, jnp.int32),
    )


def state_memory_bytes(cfg: ExploreConfig) -> int:
    """Bytes of one room's ``AgentState`` (the formula of the module docstring)."""
    n_x, n_y = cfg.map.shape
    l_x, l_y = cfg.lat_shape
    return (
        6 * n_x * n_y + 2 * l_x * l_y + 20 * cfg.walk_capacity + 4 * (cfg.retrace_budget + 1) + 62
    )


def lattice_pose(pose: Array, cfg: ExploreConfig) -> tuple[Array, Array, Array]:
    """(..., 5) poses -> lattice position (..., 2) (clipped), heading (...), pitch step (...)."""
    top = jnp.asarray(cfg.lat_shape) - 1
    pos = jnp.clip(world_to_lattice(pose[..., :2], cfg.map, cfg.lattice), 0, top)
    return pos, yaw_to_heading(pose[..., 3]), jnp.round(pose[..., 4] / LOOK_RAD).astype(jnp.int32)


def perceive(state: AgentState, obs, cfg: ExploreConfig):
    """Fold the frame in; mark a failed move; decode the pose; free lattice.

    `obs`: an observation with `depth`, `pose` and `action_success` (`envs.env.Observation`).
    Returns (state, free lattice (Lx, Ly), position (2,), heading, pitch step)."""
    pose = obs.pose.astype(jnp.float32)
    pos, heading, pitch = lattice_pose(pose, cfg)
    m = update_map(state.map, obs.depth, pose, cfg.intr, cfg.map)
    failed = (state.last_action == A.MOVE_AHEAD) & ~jnp.asarray(obs.action_success, bool)
    blocked = jnp.where(failed, ~mark_blocked(~state.blocked, pos, heading), state.blocked)
    free = lattice_free_from_obstacles(m.obstacle, cfg.lattice) & ~blocked
    return state._replace(map=m, blocked=blocked), free, pos, heading, pitch


def reach_from(free, pos, heading, cfg):
    """(Lx, Ly, 4) path length from the current pose (reversed graph: headings + 2).

    The reversed graph lets a path *start* in a blocked cell, so blocked end cells are masked.
    """
    free2 = free.at[pos[0], pos[1]].set(True)
    goal = jnp.zeros(free.shape + (4,), jnp.bool_).at[pos[0], pos[1], (heading + 2) % 4].set(True)
    d = jnp.roll(distance_to_goals(free2, goal, cfg.num_iters), 2, axis=-1)
    return jnp.where(free2[..., None], d, UNREACHABLE)


def nav_action(free, goal_mask, pos, heading, cfg):
    """CONVENTIONS id of the next planned move (ROTATE_LEFT if the planner has none)."""
    d_to = distance_to_goals(free, goal_mask, cfg.num_iters)
    nav = jnp.asarray(A.PLANNER_TO_ACTION, jnp.int32)[next_action(d_to, free, pos, heading)]
    return jnp.where(nav < 0, A.ROTATE_LEFT, nav)


def pitch_action(pitch, target):
    return jnp.where(pitch > target, A.LOOK_DOWN, A.LOOK_UP).astype(jnp.int32)


def idle(old: AgentState, new: AgentState, action: Array):
    """Rooms that had emitted DONE keep their state and keep emitting DONE."""
    keep = old.done
    state = jax.tree.map(lambda o, n: jnp.where(keep, o, n), old, new)
    return state, jnp.where(keep, A.DONE, action).astype(jnp.int32)
