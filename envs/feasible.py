"""Can some agent undo a change? The env's own interaction rules asked of every reachable pose.

The task generator (`envs.tasks`) keeps a task only when, for every change, some reachable
lattice pose (a cell, one of the 4 headings, one of the allowed pitches) lets the step's rule
(`envs.interaction`, the very functions `envs.env.step` applies) succeed:

- a moved object: PICKUP pointing at its centre picks it up in the start state, and DROP
  pointing at its goal centre snaps it there in the goal configuration (every other object
  at its goal, this one in the hand);
- a changed openable: OPEN_CLOSE pointing at its centre acts on it in the start state.

The frame term of the step's "seen" (some pixel of the frame shows the object) is left out:
the rules' rays alone decide, so what passes here passes in the step. Candidate cells are the
reachable cells within `envs.interaction.REACH` of the target's centre (the step's own reach
reaches a box's nearest side, a little further), at most `CELL_CAP` of them, nearest first.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs import interaction as rules
from envs import mjx_model, observe
from envs.camera import CameraConfig
from envs.env import PITCH_MAX, PITCH_MIN, pose_of

CELL_CAP = 128  # lattice cells within 1.5 m of a point: at most 113 on the 0.25 m lattice
FOVY = CameraConfig().fovy_deg
POSES = np.array([(h, p) for h in range(4) for p in range(PITCH_MIN, PITCH_MAX + 1)], np.int32)


def device_fields(fields: dict) -> dict:
    """One scene's fields (host arrays) as the rules read them on the device."""
    out = observe.device_fields({k: fields[k] for k in observe.RENDER_FIELDS
                                 + mjx_model.MODEL_FIELDS})
    for k in ("obj_valid", "open_valid"):
        out[k] = jnp.asarray(np.asarray(fields[k]).astype(bool))
    for k in ("obj_half", "open_qmax"):
        out[k] = jnp.asarray(np.asarray(fields[k]), jnp.float32)
    return out


def _kinematics(family, fields, qpos):
    xpos, xmat, _ = mjx_model.kinematics(mjx_model.template(family), fields, qpos)
    return xpos, xmat, observe.room_table(family, fields)


def _over_poses(cells, cell_ok, per_pose):
    """Whether `per_pose(xy, heading, pitch, sight)` holds for some valid cell and pose."""
    def cell(xy, ok):
        hs, ps = jnp.asarray(POSES[:, 0]), jnp.asarray(POSES[:, 1])
        return ok & jnp.any(jax.vmap(lambda h, p: per_pose(xy, h, p))(hs, ps))
    return jnp.any(jax.vmap(cell)(cells, cell_ok))


@functools.lru_cache(maxsize=None)
def _pickup_fn(family: str):
    def fn(fields, qpos, cells, cell_ok, slot):
        xpos, xmat, table = _kinematics(family, fields, qpos)
        targets, owner, slack = rules.sight_targets(family, fields, qpos, xpos)
        point = rules.object_boxes(family, fields, qpos)[0][slot]

        def per_pose(xy, h, p):
            sight = rules.in_sight(xpos, xmat, table, rules.camera_at(xy), targets, owner,
                                   slack, family)
            frame = rules.in_frame(pose_of(xy, h, p), targets, FOVY)
            seen_obj, _ = rules.seen_slots(family, sight, frame)
            ok, k = rules.pickup_choice(family, fields, qpos, xy, point, seen_obj)
            return ok & (k == slot)
        return _over_poses(cells, cell_ok, per_pose)
    return jax.jit(fn)


@functools.lru_cache(maxsize=None)
def _open_fn(family: str):
    lay = rules.slot_maps(family)[0]

    def fn(fields, qpos, cells, cell_ok, k):
        xpos, xmat, table = _kinematics(family, fields, qpos)
        targets, owner, slack = rules.sight_targets(family, fields, qpos, xpos)
        point = xpos[jnp.asarray(lay.openable_geoms)[k]]

        def per_pose(xy, h, p):
            sight = rules.in_sight(xpos, xmat, table, rules.camera_at(xy), targets, owner,
                                   slack, family)
            frame = rules.in_frame(pose_of(xy, h, p), targets, FOVY)
            _, seen_open = rules.seen_slots(family, sight, frame)
            ok, j = rules.open_choice(family, fields, xpos, xmat, xy, point, seen_open)
            return ok & (j == k)
        return _over_poses(cells, cell_ok, per_pose)
    return jax.jit(fn)


@functools.lru_cache(maxsize=None)
def _snap_fn(family: str):
    lay = rules.slot_maps(family)[0]
    park = jnp.asarray(rules.park_positions(family))

    def fn(fields, goal_qpos, cells, cell_ok, slot):
        adr = jnp.asarray(lay.obj_qpos)[slot] + jnp.arange(3)
        held_q = goal_qpos.at[adr].set(park[slot])  # the object is in the hand
        xpos, xmat, table = _kinematics(family, fields, held_q)
        gp = rules.object_boxes(family, fields, goal_qpos)[0][slot]
        g_t, g_o, g_s = rules.goal_ray(gp, fields["obj_half"][slot])

        def per_pose(xy, h, p):
            sight = rules.in_sight(xpos, xmat, table, rules.camera_at(xy), g_t, g_o, g_s,
                                   family)[0]
            return rules.snap_ok(pose_of(xy, h, p), gp, gp, sight, FOVY)
        return _over_poses(cells, cell_ok, per_pose)
    return jax.jit(fn)


def candidate_cells(cells: np.ndarray, centre: np.ndarray):
    """(CELL_CAP, 2) float32 cells within `REACH` of `centre` (nearest first) and their mask."""
    d = np.linalg.norm(cells - np.asarray(centre)[:2], axis=1)
    near = np.flatnonzero(d <= rules.REACH + 1e-6)
    near = near[np.argsort(d[near], kind="stable")][:CELL_CAP]
    out = np.zeros((CELL_CAP, 2), np.float32)
    out[:len(near)] = cells[near]
    ok = np.zeros(CELL_CAP, bool)
    ok[:len(near)] = True
    return out, ok


class Feasibility:
    """The three questions for one scene (its device fields built once)."""

    def __init__(self, family: str, fields: dict):
        self.family = family
        self.fields = device_fields(fields)

    def _ask(self, fn, qpos, cells, slot: int, centre) -> bool:
        c, ok = candidate_cells(cells, centre)
        if not ok.any():
            return False
        return bool(fn(self.family)(self.fields, jnp.asarray(qpos, jnp.float32), c, ok,
                                    jnp.int32(slot)))

    def can_pick_up(self, qpos, cells, slot: int, centre) -> bool:
        return self._ask(_pickup_fn, qpos, cells, slot, centre)

    def can_snap(self, goal_qpos, cells, slot: int, centre) -> bool:
        return self._ask(_snap_fn, goal_qpos, cells, slot, centre)

    def can_open_close(self, qpos, cells, k: int, centre) -> bool:
        return self._ask(_open_fn, qpos, cells, k, centre)
