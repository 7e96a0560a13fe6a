"""Execution of rearrangement goals: go to the object, pick it up, go to its place, put it down.

A goal is a pair of points: `pick`, where the object is now (the protruding centroid), and
`place`, where it belongs (the moved centroid); an openable's goal has the two points close
together. One room, vmapped outside; fixed shapes; a state machine written with masks.

- **Order.** The next goal is the nearest one (straight line to its pick point) whose place
  is not taken by another goal's object; a goal whose place is taken waits for that one
  (chains). When none is pending, goals abandoned for want of an approach pose, of a view or
  of budget get one more try with the episode's remaining steps; then `DONE`.
- **Approach poses** (`approach_costs`): lattice poses 0.3-1.5 m from the target, heading
  towards it, free on the agent's lattice and not yet tried for this leg. A pose from which
  the agent's height map (`height_map`: the highest point seen in each map cell, from the
  walkthrough frames and every frame since) shows a clear line of sight from the camera to
  the target is preferred by `NO_SIGHT_COST` steps over one without; the planner goes to the
  cheapest (path length plus that cost).
- **Paths** run on the agent's lattice (free: no obstacle cell within the footprint's 0.2 m),
  and through cells clear only to `TIGHT_RADIUS` at `TIGHT_COST` a move: 5 cm map cells put
  an obstacle up to 3.5 cm nearer than it is, which closes doorways and gaps the agent fits
  through. A refused move marks the cell blocked, as everywhere.
- **At the pose** the camera is tilted towards the target (`target_pitch`), then the current
  depth frame is checked (`in_view`): the target projects into the frame and the depth there
  is not much shorter than the target's distance. If not, the pose is marked tried and the
  next one is planned; otherwise `PICKUP` / `DROP` / `OPEN_CLOSE` at the target.
- **Outcomes.** A failed `PICKUP` of a goal whose points are close (an openable, or a lone
  protruding entity) is followed by `OPEN_CLOSE` at once; otherwise, and after a failed
  `OPEN_CLOSE`, another pose is tried (`PICK_TRIES` in all). A `DROP` that snaps places the
  object; one that does not releases it where the hand is (RoomR 2023) and ends the goal.
- **Budget**: `nav_budget` navigation actions (moves and turns: the paper's "navigation
  step limit for each object's rearrangement", 50) for each leg of a goal, to the object and
  then to its place; spent while holding, the object is put down where the hand is.

Each goal's fate is recorded (`OUTCOMES`); `report` counts them (`REPORT_KEYS`), so that
`goals = placed + opened + the fail_* counts`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cavr_jax import actions as A
from cavr_jax.geometry import Intrinsics, camera_rotation, depth_to_world, valid_depth
from cavr_jax.mapping import MapConfig, in_grid, world_to_cell
from cavr_jax.navigation import ExploreConfig, perceive, pitch_action
from cavr_jax.navigation import AgentState
from cavr_jax.planning import UNREACHABLE, distance_from_costs, lattice_free_from_obstacles, \
    lattice_to_world, next_action, world_to_lattice

GO_PICK, GO_DROP, TRY_OPEN = 0, 1, 2
NEAR = 0.3  # m, the nearest pose (horizontally) from which to act on a target
# m, the farthest, per phase (pick, drop, open): the rules reach 1.5 m from the agent's axis,
# to the goal centre for the snap and to the nearest side of the box otherwise
FAR = (1.5, 1.45, 1.5)
FACING_DEG = 44.0  # the target's bearing within this of the heading (the frame's half width)
PICK_TRIES = 4  # approach poses tried for a pick-up (and open/close) before giving up
DROP_TRIES = 2  # refused drops (object still in hand) before giving up
MAX_ATTEMPTS = 2  # a goal abandoned for want of a pose, a view or budget is tried once more
OPEN_PAIR = 0.5  # m, pick and place this close: the goal may be an openable
CHAIN_RADIUS = 0.4  # m, a goal's place this close to another goal's object is taken
SIGHT_COST = 12.0  # planner steps: a pose with sight on the height map, not seen from in a frame
NO_SIGHT_COST = 50.0  # planner steps (a per-object budget): a pose without line of sight
WALK_TOLERANCE = (0.2, 0.35)  # m, `in_view` of the pick / place point in a walkthrough frame
SIGHT_SAMPLES = 48  # points along each sight line (under a map cell apart)
SIGHT_STOP = 0.3  # m, the sight line stops this far (horizontally) short of the target ...
SIGHT_NEAR = 0.1  # m, ... but for cells this far and higher than the target by OWN_HEIGHT
OWN_HEIGHT = 0.3  # m, (the object itself is lower): what overhangs a target hides it
SIGHT_MARGIN = 0.05  # m, a cell blocks the line when its top is this much above it
VIEW_TOLERANCE = (0.35, 0.15, 0.35)  # m, per phase: depth may fall this short of the target
TOP_UNIT = 0.02  # m, height map quantum (uint8: up to 5.1 m)
TIGHT_RADIUS = 0.175  # m, a cell this clear of obstacle cells (not the footprint's 0.2) ...
TIGHT_COST = 3.0  # planner steps, ... may be entered at this cost (the map is 5 cm cells)

# the fate of a goal
OUTCOMES = ("pending", "placed", "opened", "released", "no_approach", "not_in_view", "missed",
            "refused", "budget", "budget_held")
(PENDING, PLACED, OPENED, RELEASED, NO_APPROACH, NOT_IN_VIEW, MISSED, REFUSED, BUDGET,
 BUDGET_HELD) = range(len(OUTCOMES))
RETRYABLE = (NO_APPROACH, NOT_IN_VIEW, BUDGET)
FAIL_MEANING = {
    "unfinished": "the episode's steps ran out before the goal was done",
    "released": "dropped at the place without a snap (the object fell from the hand)",
    "no_approach": "no reachable approach pose on the agent's map",
    "not_in_view": "the target never in view from the approach poses reached",
    "missed": "the pick-up point missed every object (and openable)",
    "refused": "the drop refused with the object still in hand",
    "budget": "the per-object budget spent before the pick-up",
    "budget_held": "the per-object budget spent while holding: put down without a snap",
}
FAIL_KEYS = tuple(f"fail_{k}" for k in FAIL_MEANING)
REPORT_KEYS = ("goals", "picked", "placed", "opened", "released") + FAIL_KEYS


class ExecState(NamedTuple):
    """Executor state: K goals (pick and place points), their fates, the current leg."""

    pick: jax.Array  # (K, 3)
    place: jax.Array  # (K, 3)
    valid: jax.Array  # (K,) bool
    outcome: jax.Array  # (K,) int32 index into OUTCOMES
    attempts: jax.Array  # (K,) int32 times the goal was started
    goal: jax.Array  # () int32 current goal (K: none yet / finished)
    phase: jax.Array  # () int32 GO_PICK, GO_DROP, TRY_OPEN
    nav_steps: jax.Array  # () int32 navigation actions spent on the current goal
    tried: jax.Array  # (Lx, Ly) bool approach cells tried for the current leg
    tried_pick: jax.Array  # (K, Lx, Ly) bool pick-up cells tried, kept for a second attempt
    tries: jax.Array  # () int32 failed interactions of the current leg
    views: jax.Array  # () int32 poses of the current goal whose view check failed
    stuck: jax.Array  # () bool no approach pose left: end the goal
    giving_up: jax.Array  # () int32 the last DROP put the object down: the goal's fate, else 0
    last_action: jax.Array  # () int32
    done: jax.Array  # () bool
    picked: jax.Array  # () int32 successful pick-ups
    released: jax.Array  # () int32 drops that emptied the hand without a snap
    top: jax.Array  # (n_x, n_y) uint8 height map, TOP_UNIT steps
    seen: jax.Array  # (K, 2, Lx, Ly) bool cells a walkthrough frame saw the pick / place from


def height_map(depth, pose, intr: Intrinsics, mcfg: MapConfig, top=None):
    """(n_x, n_y) uint8: the highest point (above the floor) seen in each map cell, in
    `TOP_UNIT` steps, from frames `depth` (..., H, W) at poses (..., 5), folded into `top`."""
    n_x, n_y = mcfg.shape
    if top is None:
        top = jnp.zeros((n_x, n_y), jnp.uint8)
    pts = jax.vmap(lambda d, p: depth_to_world(d, p, intr))(
        depth.reshape((-1,) + depth.shape[-2:]), pose.reshape(-1, 5)).reshape(-1, 3)
    ok = valid_depth(depth, min(mcfg.max_range, intr.max_range)).reshape(-1)
    ok = ok & jnp.isfinite(pts).all(-1) & (pts[:, 2] > mcfg.floor_margin)
    cell = world_to_cell(pts, mcfg)
    ok = ok & in_grid(cell, mcfg)
    q = jnp.clip(jnp.round(pts[:, 2] / TOP_UNIT), 0, 255).astype(jnp.uint8)
    flat = jnp.where(ok, cell[:, 0] * n_y + cell[:, 1], n_x * n_y)
    return top.reshape(-1).at[flat].max(q, mode="drop").reshape(n_x, n_y)


def init_exec_state(pick, place, valid, cfg: ExploreConfig, frames=None) -> ExecState:
    """Goals (invalid rows are skipped); `frames`: the walkthrough's kept `(depth (T, H, W),
    pose (T, 5))` (`ExploreConfig.keep_frame`), which start the height map and say where each
    target was seen from."""
    z = jnp.int32(0)
    pick, place = jnp.asarray(pick, jnp.float32), jnp.asarray(place, jnp.float32)
    k = jnp.asarray(valid).shape[0]
    if frames is None:
        top = jnp.zeros(cfg.map.shape, jnp.uint8)
        seen = jnp.zeros((k, 2) + cfg.lat_shape, bool)
    else:
        depth, pose = frames
        top = height_map(depth, pose, cfg.kept_intr, cfg.map)
        tol = jnp.asarray(WALK_TOLERANCE)
        seen = jax.vmap(lambda pts: jax.vmap(
            lambda t, e: seen_from(depth, pose, t, e, cfg))(pts, tol))(jnp.stack([pick, place], 1))
    return ExecState(jnp.asarray(pick, jnp.float32), jnp.asarray(place, jnp.float32),
                     jnp.asarray(valid, bool), jnp.zeros(k, jnp.int32), jnp.zeros(k, jnp.int32),
                     jnp.int32(k), z, z, jnp.zeros(cfg.lat_shape, bool),
                     jnp.zeros((k,) + cfg.lat_shape, bool), z, z, jnp.bool_(False),
                     z, jnp.int32(-1), jnp.bool_(False), z, z,
                     jnp.asarray(top, jnp.uint8), seen)


def target_pitch(cam, target):
    """The pitch step (of `LOOK_STEP_DEG`, -2..1) nearest the direction of `target`."""
    horiz = jnp.linalg.norm(target[:2] - cam[:2])
    ang = jnp.arctan2(target[2] - cam[2], jnp.maximum(horiz, 1e-3))
    return jnp.clip(jnp.round(ang / jnp.deg2rad(A.LOOK_STEP_DEG)), -2, 1).astype(jnp.int32)


def _window(target, cfg: ExploreConfig):
    """The lattice window that holds every pose of the band around `target`:
    (origin (2,) int32, indices (S, S, 2))."""
    r = int(np.ceil(max(FAR) / (cfg.lattice.stride * cfg.lattice.cell_size))) + 1
    size = 2 * r + 1
    shape = jnp.asarray(cfg.lat_shape)
    c = world_to_lattice(target[:2], cfg.map, cfg.lattice)
    origin = jnp.clip(c - r, 0, jnp.maximum(shape - size, 0)).astype(jnp.int32)
    size_x, size_y = min(size, cfg.lat_shape[0]), min(size, cfg.lat_shape[1])
    ij = jnp.stack(jnp.meshgrid(jnp.arange(size_x), jnp.arange(size_y), indexing="ij"), -1)
    return origin, ij + origin


def _facing(v):
    """(..., 4) bool: headings whose direction is within `FACING_DEG` of the vectors v."""
    ang = jnp.arctan2(v[..., 1], v[..., 0])
    diff = ang[..., None] - jnp.arange(4) * (jnp.pi / 2)
    diff = jnp.abs((diff + jnp.pi) % (2 * jnp.pi) - jnp.pi)
    return diff <= jnp.deg2rad(FACING_DEG)


def line_of_sight(top, cams, target, mcfg: MapConfig):
    """(...) bool: the segment from each camera (..., 3) to `target` (3,) passes above every
    cell of the height map, but for the cells within `SIGHT_STOP` of the target horizontally
    (the object and what it stands on), where only a cell between `SIGHT_NEAR` and
    `SIGHT_STOP` away and more than `OWN_HEIGHT` above the target counts (an overhang)."""
    s = jnp.linspace(0.0, 1.0, SIGHT_SAMPLES)
    v = target - cams  # (..., 3)
    horiz = jnp.linalg.norm(v[..., :2], axis=-1, keepdims=True)
    pts = cams[..., None, :] + s[:, None] * v[..., None, :]  # (..., S, 3)
    r = (1.0 - s) * horiz
    cell = world_to_cell(pts, mcfg)
    inside = in_grid(cell, mcfg)
    n_x, n_y = mcfg.shape
    h = top[jnp.clip(cell[..., 0], 0, n_x - 1), jnp.clip(cell[..., 1], 0, n_y - 1)]
    h = h.astype(jnp.float32) * TOP_UNIT
    counts = (r > SIGHT_STOP) | ((r > SIGHT_NEAR) & (h > target[2] + OWN_HEIGHT))
    blocked = inside & counts & (h > pts[..., 2] + SIGHT_MARGIN)
    return ~jnp.any(blocked, axis=-1)


def approach_costs(target, free, tried, top, cam_z, seen, far, cfg: ExploreConfig):
    """(Lx, Ly, 4) the planner's goal costs for acting on `target`: at a band pose, 0 where a
    recorded frame saw the target from (`seen` (Lx, Ly)), `SIGHT_COST` where the height map
    shows a clear line of sight (from a camera `cam_z` above the floor), `NO_SIGHT_COST`
    elsewhere; `UNREACHABLE` off the band."""
    origin, ij = _window(target, cfg)
    xy = lattice_to_world(ij, cfg.map, cfg.lattice)
    v = target[:2] - xy
    d = jnp.linalg.norm(v, axis=-1)
    fr = free[ij[..., 0], ij[..., 1]] & ~tried[ij[..., 0], ij[..., 1]]
    band = (d >= NEAR) & (d <= far) & fr
    cams = jnp.concatenate([xy, jnp.full(xy.shape[:-1] + (1,), cam_z)], -1)
    sight = line_of_sight(top, cams, target, cfg.map)
    cost = jnp.where(seen[ij[..., 0], ij[..., 1]], 0.0,
                     jnp.where(sight, SIGHT_COST, NO_SIGHT_COST))
    win = jnp.where(band[..., None] & _facing(v), cost[..., None], UNREACHABLE)
    full = jnp.full(cfg.lat_shape + (4,), UNREACHABLE, jnp.float32)
    return jax.lax.dynamic_update_slice(full, win.astype(jnp.float32),
                                        (origin[0], origin[1], jnp.int32(0)))


def in_view(depth, pose, target, tolerance, intr: Intrinsics):
    """() bool: `target` projects into the frame and the depth of the four pixels around its
    projection is at least its distance minus `tolerance` (nothing much nearer hides it)."""
    cam = pose[:3]
    # camera axes: right, up, backward
    local = jnp.matmul(target - cam, camera_rotation(pose), precision="highest")
    ahead = -local[2]
    f = intr.focal_px
    safe = jnp.maximum(ahead, 1e-6)
    u = local[0] / safe * f + intr.width / 2.0 - 0.5  # in pixel-centre units
    v = -local[1] / safe * f + intr.height / 2.0 - 0.5
    inside = (ahead > 0.05) & (u >= -0.5) & (u < intr.width - 0.5) & (v >= -0.5) & (
        v < intr.height - 0.5)
    cols = jnp.clip(jnp.floor(u).astype(jnp.int32) + jnp.array([0, 1]), 0, intr.width - 1)
    rows = jnp.clip(jnp.floor(v).astype(jnp.int32) + jnp.array([0, 1]), 0, intr.height - 1)
    seen = depth[rows[:, None], cols[None, :]].min()
    return inside & (seen >= jnp.linalg.norm(target - cam) - tolerance)


def seen_from(depth, pose, target, tolerance, cfg: ExploreConfig):
    """(Lx, Ly) bool: lattice cells from which a kept walkthrough frame (`depth` (T, H, W) at
    `pose` (T, 5); all-zero depth rows are empty) shows `target` in view (`in_view`)."""
    vis = jax.vmap(lambda d, p: in_view(d, p, target, tolerance, cfg.kept_intr))(depth, pose)
    vis = vis & (depth.max(axis=(1, 2)) > 0)
    cell = world_to_lattice(pose[:, :2], cfg.map, cfg.lattice)
    lx, ly = cfg.lat_shape
    ok = vis & (cell >= 0).all(-1) & (cell[:, 0] < lx) & (cell[:, 1] < ly)
    i = jnp.where(ok, cell[:, 0], lx)
    return jnp.zeros((lx, ly), bool).at[i, cell[:, 1]].set(True, mode="drop")


def next_goal(ex: ExecState, xy):
    """(goal, found): the nearest pending goal whose place is free; else a retry."""
    k = ex.valid.shape[0]
    pending = ex.valid & (ex.outcome == PENDING)
    retry = ex.valid & jnp.isin(ex.outcome, jnp.asarray(RETRYABLE)) & (ex.attempts < MAX_ATTEMPTS)
    # goal i's place is taken when another open goal's object sits there
    near = jnp.linalg.norm(ex.place[:, None] - ex.pick[None], axis=-1) <= CHAIN_RADIUS
    taken = jnp.any(near & ~jnp.eye(k, dtype=bool) & (pending | retry)[None], axis=1)
    dist = jnp.linalg.norm(ex.pick[:, :2] - xy, axis=-1)
    cost = dist + 100.0 * taken + 1000.0 * ~pending
    cost = jnp.where(pending | retry, cost, jnp.inf)
    return jnp.argmin(cost).astype(jnp.int32), jnp.any(pending | retry)


def exec_step(ag: AgentState, ex: ExecState, obs, nav_budget, cfg: ExploreConfig):
    """One rearrangement step. Returns (agent_state, exec_state, action_id, point (3,))."""
    ag, free, pos, heading, pitch = perceive(ag, obs, cfg)
    top = height_map(obs.depth, obs.pose.astype(jnp.float32), cfg.intr, cfg.map, ex.top)
    ok = jnp.asarray(obs.action_success, bool)
    holding = jnp.asarray(obs.holding, bool)
    n_goals = ex.valid.shape[0]
    started = ex.goal < n_goals
    k = jnp.clip(ex.goal, 0, n_goals - 1)
    la = ex.last_action
    close_pair = jnp.linalg.norm(ex.pick[k] - ex.place[k]) <= OPEN_PAIR

    # -- what the last action did -----------------------------------------------------------
    picked = (la == A.PICKUP) & ok
    pick_fail = (la == A.PICKUP) & ~ok
    snapped = (la == A.DROP) & ok
    released = (la == A.DROP) & ~ok & ~holding
    refused = (la == A.DROP) & ~ok & holding
    opened = (la == A.OPEN_CLOSE) & ok
    open_fail = (la == A.OPEN_CLOSE) & ~ok
    to_open = pick_fail & close_pair
    lost_pose = (pick_fail & ~close_pair) | open_fail | refused
    tries = ex.tries + lost_pose.astype(jnp.int32)
    tried = ex.tried.at[pos[0], pos[1]].set(ex.tried[pos[0], pos[1]] | lost_pose)
    phase = jnp.where(picked, GO_DROP, jnp.where(to_open, TRY_OPEN, ex.phase))
    phase = jnp.where(open_fail, GO_PICK, phase)
    over = ex.nav_steps >= nav_budget
    fate = jnp.int32(PENDING)
    fate = jnp.where(snapped, PLACED, fate)
    fate = jnp.where(opened, OPENED, fate)
    fate = jnp.where(released, jnp.where(ex.giving_up > 0, ex.giving_up, RELEASED), fate)
    fate = jnp.where(lost_pose & (phase != GO_DROP) & (tries >= PICK_TRIES), MISSED, fate)
    fate = jnp.where(refused & (tries >= DROP_TRIES), REFUSED, fate)
    fate = jnp.where((fate == PENDING) & ex.stuck,
                     jnp.where(ex.views > 0, NOT_IN_VIEW, NO_APPROACH), fate)
    fate = jnp.where((fate == PENDING) & over & ~holding & (phase != GO_DROP), BUDGET, fate)
    ends = started & (fate != PENDING)
    outcome = ex.outcome.at[k].set(jnp.where(ends, fate, ex.outcome[k]))
    tried_pick = ex.tried_pick.at[k].set(jnp.where(ends & (phase != GO_DROP), tried,
                                                   ex.tried_pick[k]))
    # an object put down on the way is not where its pick point says: no second try
    attempts = ex.attempts.at[k].set(jnp.where(released, MAX_ATTEMPTS, ex.attempts[k]))

    # -- the next goal ----------------------------------------------------------------------
    choose = ends | ~started
    nxt, found = next_goal(ex._replace(outcome=outcome, attempts=attempts), obs.pose[:2])
    finished = ex.done | (choose & ~found)
    new_goal = choose & found
    goal = jnp.where(new_goal, nxt, jnp.where(choose, n_goals, ex.goal))
    k = jnp.clip(goal, 0, n_goals - 1)
    attempts = attempts.at[k].add(new_goal.astype(jnp.int32))
    outcome = outcome.at[k].set(jnp.where(new_goal, PENDING, outcome[k]))
    phase = jnp.where(new_goal, GO_PICK, phase)
    reset = new_goal | picked
    tried = jnp.where(new_goal, tried_pick[k], jnp.where(picked, False, tried))
    tries = jnp.where(reset, 0, tries)
    nav_steps = jnp.where(new_goal | picked, 0, ex.nav_steps)  # the budget is per leg
    views = jnp.where(new_goal, 0, ex.views)
    target = jnp.where(phase == GO_DROP, ex.place[k], ex.pick[k])

    # -- the view check at a band pose, then the plan ---------------------------------------
    # at a band pose with the camera tilted towards the target, the depth frame says whether
    # the target is in view: a pose where it is becomes the best, one where it is not is tried
    cam = obs.pose[:3]
    want = target_pitch(cam, target)
    leg_seen = ex.seen[k, (phase == GO_DROP).astype(jnp.int32)]
    costs = approach_costs(target, free, tried, top, cam[2], leg_seen,
                           jnp.asarray(FAR)[phase], cfg)
    here0 = costs[pos[0], pos[1], heading]
    checked = (here0 < UNREACHABLE) & (pitch == want)
    tol = jnp.asarray(VIEW_TOLERANCE)[phase]
    vis = in_view(obs.depth, obs.pose, target, tol, cfg.intr)
    view_fail = checked & ~vis
    tried = tried.at[pos[0], pos[1]].set(tried[pos[0], pos[1]] | view_fail)
    views = views + view_fail.astype(jnp.int32)
    here0 = jnp.where(view_fail, UNREACHABLE, jnp.where(checked, 0.0, here0))
    costs = costs.at[pos[0], pos[1], heading].set(here0)
    # the planner may squeeze through cells clear only to `TIGHT_RADIUS`, at a price: the
    # map's 5 cm cells put an obstacle up to 3.5 cm nearer than it is (a failed move marks
    # the cell blocked, as anywhere)
    tight = lattice_free_from_obstacles(
        ag.map.obstacle, dataclasses.replace(cfg.lattice, agent_radius=TIGHT_RADIUS)) & ~ag.blocked
    passable = free | tight
    enter = jnp.where(free, 1.0, TIGHT_COST)
    d = distance_from_costs(passable, costs, cfg.num_iters, enter)
    here = d[pos[0], pos[1], heading]
    at_pose = (here0 < UNREACHABLE) & (here >= here0 - 1e-3)
    move = jnp.asarray(A.PLANNER_TO_ACTION, jnp.int32)[next_action(d, passable, pos, heading,
                                                                    enter)]
    stuck = ~at_pose & ((here >= UNREACHABLE) | (move < 0))
    act = jnp.asarray([A.PICKUP, A.DROP, A.OPEN_CLOSE], jnp.int32)[phase]
    action = jnp.where(at_pose, jnp.where(pitch != want, pitch_action(pitch, want), act),
                       jnp.where(move < 0, A.ROTATE_LEFT, move))
    # out of budget, or of poses, while holding: put it down where the hand is
    over = nav_steps >= nav_budget
    give_up = holding & (phase == GO_DROP) & ~at_pose & (over | stuck)
    action = jnp.where(give_up, A.DROP, action)
    cause = jnp.where(over, BUDGET_HELD, jnp.where(views > 0, NOT_IN_VIEW, NO_APPROACH))
    done = finished | (goal >= n_goals)
    action = jnp.where(done, A.DONE, action).astype(jnp.int32)
    navigating = (action == A.MOVE_AHEAD) | (action == A.ROTATE_LEFT) | (action == A.ROTATE_RIGHT)
    new = ExecState(ex.pick, ex.place, ex.valid, outcome, attempts, goal, phase,
                    nav_steps + navigating.astype(jnp.int32), tried, tried_pick, tries, views,
                    stuck & ~give_up, jnp.where(give_up, cause, 0).astype(jnp.int32), action,
                    done,
                    ex.picked + picked, ex.released + released, top, ex.seen)
    return ag._replace(last_action=action), new, action, target.astype(jnp.float32)


def report(ex: ExecState) -> dict:
    """The executor's counts (`REPORT_KEYS`): goals given, pick-ups, snaps, open/closes,
    releases without a snap, and the goals not done by cause (pending ones: `unfinished`)."""
    out = {"goals": ex.valid.sum(), "picked": ex.picked, "released": ex.released}
    counts = {name: jnp.sum(ex.valid & (ex.outcome == i)) for i, name in enumerate(OUTCOMES)}
    out["placed"], out["opened"] = counts["placed"], counts["opened"]
    out["fail_unfinished"] = counts["pending"]
    for name in FAIL_MEANING:
        if name != "unfinished":
            out[f"fail_{name}"] = counts[name]
    return {k: jnp.asarray(out[k], jnp.int32) for k in REPORT_KEYS}


def empty_report() -> dict:
    """`report`'s keys, all 0 (an agent that has no goals)."""
    return {k: jnp.int32(0) for k in REPORT_KEYS}
