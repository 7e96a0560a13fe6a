"""Execution of rearrangement goals: go to the object, pick it up, go to its place, put it down.

A goal is a matched (protruding, moved) pair of entity centroids: the protruding centroid is
where the object is now, the moved centroid where it belongs. For each goal, in order: plan to
a lattice pose 0.5-1.25 m from the target facing it, tilt the camera towards it, `PICKUP` at
the protruding centroid; on success plan to the moved centroid and `DROP` there; when the
pickup fails the entity is taken to be part of the furniture and `OPEN_CLOSE` is tried at the
same point instead. A goal that takes more than the per-object budget is abandoned (anything
held is put down in front of the agent). `DONE` after the last goal. Fixed shapes; a state
machine written with masks; one room, vmapped outside.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cavr_jax import actions as A
from cavr_jax.navigation import ExploreConfig, nav_action, pitch_action, perceive
from cavr_jax.navigation import AgentState
from cavr_jax.planning import lattice_to_world

GO_PICK, GO_DROP, TRY_OPEN, NEXT = 0, 1, 2, 3
NEAR, FAR = 0.4, 1.4  # m, horizontal distance band of the pose from which to act
PICK_TRIES = 3  # approach poses tried before a failed pick-up counts as furniture


class ExecState(NamedTuple):
    """Executor state: goals (K, 3) pick and drop points, which goals are valid, progress."""

    pick: jax.Array  # (K, 3)
    place: jax.Array  # (K, 3)
    valid: jax.Array  # (K,) bool
    goal: jax.Array  # () int32 current goal
    phase: jax.Array  # () int32
    goal_steps: jax.Array  # () int32
    last_action: jax.Array  # () int32
    done: jax.Array  # () bool
    picked: jax.Array  # () int32 goals with a successful pickup
    placed: jax.Array  # () int32 goals with a successful drop
    opened: jax.Array  # () int32 goals with a successful open/close
    tried: jax.Array  # (Lx, Ly) bool approach cells already tried for this goal
    tries: jax.Array  # () int32 failed interactions for this goal


def init_exec_state(pick, place, valid, cfg: ExploreConfig) -> ExecState:
    """Goals in priority order (invalid rows are skipped)."""
    z = jnp.int32(0)
    return ExecState(jnp.asarray(pick, jnp.float32), jnp.asarray(place, jnp.float32),
                     jnp.asarray(valid, bool), z, z, z, jnp.int32(-1), jnp.bool_(False), z, z, z,
                     jnp.zeros(cfg.lat_shape, bool), z)


def _target_pitch(cam, target):
    horiz = jnp.linalg.norm(target[:2] - cam[:2])
    ang = jnp.arctan2(target[2] - cam[2], jnp.maximum(horiz, 1e-3))
    return jnp.clip(jnp.round(ang / jnp.deg2rad(A.LOOK_STEP_DEG)), -2, 1).astype(jnp.int32)


def _approach_mask(target, cfg: ExploreConfig):
    """(Lx, Ly, 4) lattice poses in the distance band, heading towards the target."""
    lx, ly = cfg.lat_shape
    ij = jnp.stack(jnp.meshgrid(jnp.arange(lx), jnp.arange(ly), indexing="ij"), -1)
    xy = lattice_to_world(ij, cfg.map, cfg.lattice)
    v = target[:2] - xy
    d = jnp.linalg.norm(v, axis=-1)
    ang = jnp.arctan2(v[..., 1], v[..., 0])
    heading = jnp.round(ang / (jnp.pi / 2)).astype(jnp.int32) % 4
    band = (d >= NEAR) & (d <= FAR)
    return band[..., None] & (jnp.arange(4) == heading[..., None])


def exec_step(ag: AgentState, ex: ExecState, obs, nav_budget, cfg: ExploreConfig):
    """One rearrangement step. Returns (agent_state, exec_state, action_id, point (3,))."""
    ag, free, pos, heading, pitch = perceive(ag, obs, cfg)
    ok = jnp.asarray(obs.action_success, bool)
    holding = jnp.asarray(obs.holding, bool)
    k = jnp.clip(ex.goal, 0, ex.valid.shape[0] - 1)
    # Outcome of the last interaction.
    phase = ex.phase
    picked = (ex.last_action == A.PICKUP) & ok
    pick_failed = (ex.last_action == A.PICKUP) & ~ok
    # a drop that does not snap to the goal fails but still empties the hand (RoomR's rule)
    dropped = (ex.last_action == A.DROP) & (ok | ~holding)
    opened = (ex.last_action == A.OPEN_CLOSE)
    retry = pick_failed & (ex.tries + 1 < PICK_TRIES)
    tried = jnp.where(pick_failed, ex.tried.at[pos[0], pos[1]].set(True), ex.tried)
    tries = ex.tries + pick_failed.astype(jnp.int32)
    phase = jnp.where(picked, GO_DROP, phase)
    phase = jnp.where(pick_failed & ~retry, TRY_OPEN, phase)
    phase = jnp.where(dropped | opened, NEXT, phase)
    over = ex.goal_steps >= nav_budget
    phase = jnp.where(over & ~holding, NEXT, phase)
    # Advance to the next valid goal.
    idx = jnp.arange(ex.valid.shape[0])
    nxt = jnp.argmax(ex.valid & (idx > ex.goal))
    has_next = jnp.any(ex.valid & (idx > ex.goal))
    first = jnp.argmax(ex.valid)
    start = (ex.last_action < 0)
    goal = jnp.where(start, first, jnp.where(phase == NEXT, jnp.where(has_next, nxt, ex.valid.shape[0]), ex.goal))
    finished = (goal >= ex.valid.shape[0]) | ~jnp.any(ex.valid)
    phase = jnp.where((phase == NEXT) | start, GO_PICK, phase)
    new_goal = (goal != ex.goal) | start
    goal_steps = jnp.where(new_goal, 0, ex.goal_steps + 1)
    tried = jnp.where(new_goal | picked, False, tried)
    tries = jnp.where(new_goal | picked, 0, tries)
    k = jnp.clip(goal, 0, ex.valid.shape[0] - 1)
    target = jnp.where(phase == GO_DROP, ex.place[k], ex.pick[k])

    cam = obs.pose[:3]
    mask = _approach_mask(target, cfg) & ~tried[..., None]
    at_pose = mask[pos[0], pos[1], heading]
    want_pitch = _target_pitch(cam, target)
    nav = nav_action(free, mask, pos, heading, cfg)
    act = jnp.where(phase == GO_PICK, A.PICKUP, jnp.where(phase == GO_DROP, A.DROP,
                                                          A.OPEN_CLOSE))
    action = jnp.where(at_pose, jnp.where(pitch != want_pitch, pitch_action(pitch, want_pitch),
                                          act), nav)
    # Over budget while holding: put it down in front of the agent.
    yaw = obs.pose[3]
    front = jnp.array([cam[0] + 0.6 * jnp.cos(yaw), cam[1] + 0.6 * jnp.sin(yaw), 0.0])
    give_up = over & holding
    action = jnp.where(give_up, A.DROP, action)
    point = jnp.where(give_up, front, target)
    action = jnp.where(finished | ex.done, A.DONE, action).astype(jnp.int32)
    new = ExecState(ex.pick, ex.place, ex.valid, goal, phase, goal_steps, action,
                    ex.done | finished, ex.picked + picked, ex.placed + (dropped & ok),
                    ex.opened + (opened & ok), tried, tries)
    return ag._replace(last_action=action), new, action, point.astype(jnp.float32)
