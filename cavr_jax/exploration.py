"""Closer-aligned-retrace exploration (the walkthrough) and the coverage baseline.

Pure one-room step functions ``(state, obs, ...) -> (state, action_id)``: vmap them over rooms
(and over ``ExploreParams`` for an ``epsilon_d`` sweep), scan them over a fixed number of
steps; a room that emitted ``DONE`` idles under a mask.

Targets live on lattice *blocks* (the ``stride x stride`` map cells of a lattice cell). Block
distance = min ``m_o`` of its cells (sparse frames leave holes in cells, not in blocks). A
block is a target when seen only from farther than ``epsilon_d``, or when never seen but
4-adjacent to an open seen-floor block (a frontier; unseen blocks inside walls or outside the
room never are). Unseen frontier blocks are worth ``unseen_value`` (100 m): the paper's
"highest m_o first" with never-seen = infinity. A target still above ``epsilon_d`` after
``max_attempts`` waypoint frames (arrival, look-around; at the walking pitch) with it in the
view wedge is dropped (occluded): this bounds the waypoints, so exploration ends.

Closer-aligned waypoint: among free, reachable lattice poses (not the current one) on seen
floor, ``score`` = max target value in the pose's view wedge (blocks at ``min_view_dist`` ..
``min(epsilon_d, max_view_radius)``, within ``view_half_angle_deg`` of the heading); the
highest ``level = floor(score / score_bin) + 1`` wins, ties go to the shortest path. A goal is
kept until reached, useless or ``goal_patience`` steps old. At a waypoint at least
``sweep_spacing`` from the last sweep the agent runs ``look_around`` (default: three left
turns); the episode starts with one sweep. It walks at ``walk_pitch_deg`` = -30: at 1.5 m and
90 deg FOV the floor shows from 0.4 m, at pitch 0 only beyond 1.5 m. ``DONE`` when no
candidate pose is left or after ``budget`` actions. Unknown cells are planned through; a
failed ``MOVE_AHEAD`` blocks the lattice cell ahead for good.

Semantic search (``semantic_step``, after MaSS): CAVR's targets, ranked by a learned prior of
where objects lie instead of by ``m_o``.

Coverage (TIDEE-style): a random reachable cell whose block was never seen, kept until
reached, seen, unreachable or stale; ``DONE`` when none is left (``coverage_wander``: random
known-floor cells until the budget ends).

The unshuffle retrace of the recorded walkthrough is in ``cavr_jax.retrace``.

Memory per room (``state_memory_bytes``): ``6 n_x n_y + 2 L_x L_y + 20 T_w + 4 (T_u + 1) + 62``
bytes (maps; blocked, attempts; poses; alignment; scalars). Per step transients: a few
``L_x L_y 4`` arrays (the wedge max is ``4 K`` static shifted slices, ``K = wedge_size``, 97
at 3 m and 0.25 m) and one frame of points.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from cavr_jax import actions as A
from cavr_jax.navigation import (
    AgentState,
    ExploreConfig,
    idle,
    init_agent_state,
    lattice_pose,
    nav_action,
    perceive,
    pitch_action,
    reach_from,
    state_memory_bytes,
)
from cavr_jax.mapping import MapState
from cavr_jax.planning import UNREACHABLE, lattice_free_from_obstacles

__all__ = ["AgentState", "ExploreConfig", "ExploreParams", "SEMANTIC_LEVELS", "block_stats",
           "coverage_step", "default_params", "explore_step", "init_agent_state",
           "pending_targets", "pool_blocks", "semantic_step", "state_memory_bytes", "wedge_size"]

_LEVEL_SCALE = 1e4  # level * scale - path length: path lengths stay far below the scale


class ExploreParams(NamedTuple):
    """Traced parameters; ``epsilon_d``: () float32 (vmap a (E,) array for a sweep).

    ``budget``: optional () int32 walkthrough actions of this task (RoomR gives the agent its
    step budget); capped at the static ``ExploreConfig.budget``, which sizes the buffers.
    """

    epsilon_d: Array
    budget: Array | None = None


def default_params(epsilon_d: float = 1.5) -> ExploreParams:
    return ExploreParams(jnp.float32(epsilon_d))


def _wedge(cfg: ExploreConfig) -> tuple[np.ndarray, np.ndarray]:
    """Static view wedge: offsets (4, K, 2) per heading and their distances (K,) in metres."""
    step = cfg.lattice.stride * cfg.map.cell_size
    r = int(cfg.max_view_radius / step + 1e-6)
    da, db = (
        g.ravel() for g in np.meshgrid(np.arange(1, r + 1), np.arange(-r, r + 1), indexing="ij")
    )
    dist = np.hypot(da, db) * step
    tan = math.tan(math.radians(cfg.view_half_angle_deg))
    keep = (np.abs(db) <= da * tan + 1e-6) & (dist >= cfg.min_view_dist - 1e-6)
    keep &= dist <= cfg.max_view_radius + 1e-6
    da, db, dist = da[keep], db[keep], dist[keep]
    offs = np.stack([np.stack(o, -1) for o in ((da, db), (-db, da), (-da, -db), (db, -da))])
    return offs.astype(np.int32), dist.astype(np.float32)


def wedge_size(cfg: ExploreConfig) -> int:
    """K, the number of lattice blocks in the view wedge."""
    return int(_wedge(cfg)[1].shape[0])


def _pool(x: Array, cfg: ExploreConfig, fn, fill) -> Array:
    """Reduce map cells to lattice blocks: (n_x, n_y) -> (Lx, Ly)."""
    s, off = cfg.lattice.stride, cfg.lattice.offset
    lat = cfg.lat_shape
    pads, sl = [], []
    for n, lk in zip(x.shape, lat):
        start = off - s // 2
        lo, hi = max(0, -start), max(0, start + lk * s - n)
        pads.append((lo, hi))
        sl.append(slice(start + lo, start + lo + lk * s))
    xp = jnp.pad(x, pads, constant_values=fill)[tuple(sl)]
    return fn(xp.reshape(lat[0], s, lat[1], s), axis=(1, 3))


def pool_blocks(x: Array, cfg: ExploreConfig, fn, fill) -> Array:
    """Map cells (n_x, n_y) reduced to lattice blocks (Lx, Ly) by ``fn`` (e.g. ``jnp.mean``;
    cells outside the map count as ``fill``)."""
    return _pool(x, cfg, fn, fill)


def block_stats(m: MapState, cfg: ExploreConfig) -> tuple[Array, Array, Array]:
    """Per lattice block (Lx, Ly): min ``m_o`` (inf = unseen), seen floor, seen obstacle."""
    return (
        _pool(m.observation_distance, cfg, jnp.min, jnp.inf),
        _pool(m.explored_free, cfg, jnp.any, False),
        _pool(m.obstacle, cfg, jnp.any, False),
    )


def _targets(m, attempts, eps, cfg):
    """Target values (Lx, Ly) (0 = none), block m_o, block floor."""
    blk_mo, floor, obst = block_stats(m, cfg)
    seen = jnp.isfinite(blk_mo)
    fp = jnp.pad(floor & ~obst, 1)  # open floor: a block holding a wall face is no frontier
    near = fp[2:, 1:-1] | fp[:-2, 1:-1] | fp[1:-1, 2:] | fp[1:-1, :-2]
    tgt = ((seen & (blk_mo > eps)) | (~seen & near)) & (attempts < cfg.max_attempts)
    value = jnp.where(tgt, jnp.where(seen, blk_mo, cfg.unseen_value), 0.0)
    return value.astype(jnp.float32), blk_mo, floor


def _wedge_scores(value: Array, eps: Array, cfg: ExploreConfig) -> Array:
    """(Lx, Ly, 4): max target value in the view wedge of every pose."""
    offs, dist = _wedge(cfg)
    r = int(np.abs(offs).max())
    lx, ly = value.shape
    vp = jnp.pad(value, r)
    out = []
    for h in range(4):  # static: K shifted slices per heading (no (Lx, Ly, 4, K) gather)
        acc = jnp.zeros((lx, ly), jnp.float32)
        for (da, db), d in zip(offs[h], dist):
            shifted = vp[r + da : r + da + lx, r + db : r + db + ly]
            acc = jnp.maximum(acc, jnp.where(d <= eps, shifted, 0.0))
        out.append(acc)
    return jnp.stack(out, axis=-1)


def _count_attempts(attempts, value, pos, heading, eps, cfg):
    """+1 for every target block in the wedge of the current pose (saturating)."""
    offs, dist = _wedge(cfg)
    lx, ly = value.shape
    cells = pos + jnp.asarray(offs)[heading]  # (K, 2)
    inside = (cells >= 0).all(-1) & (cells[:, 0] < lx) & (cells[:, 1] < ly)
    safe = jnp.clip(cells, 0, jnp.asarray([lx - 1, ly - 1]))
    hit = inside & (jnp.asarray(dist) <= eps) & (value[safe[:, 0], safe[:, 1]] > 0)
    i, j = jnp.where(hit, cells[:, 0], lx), jnp.where(hit, cells[:, 1], ly)
    out = attempts.at[i, j].add(jnp.int8(1), mode="drop")
    return jnp.minimum(out, jnp.int8(cfg.max_attempts))


def _car_candidates(value, floor, free, d_from, eps, cfg):
    """Candidate poses (Lx, Ly, 4) and their utility (level * scale - path length)."""
    score = _wedge_scores(value, eps, cfg)
    level = jnp.where(score > 0, jnp.floor(score / cfg.score_bin) + 1.0, 0.0)
    reach = (d_from < UNREACHABLE) & (d_from > 0)
    cand = floor[..., None] & free[..., None] & reach & (level > 0)
    return cand, jnp.where(cand, level * _LEVEL_SCALE - d_from, -jnp.inf)


SEMANTIC_LEVELS = 10  # the semantic walkthrough ranks target blocks by tenths of the prior


def _walk_step(state, obs, eps, cfg: ExploreConfig, coverage: bool, budget=None, prior=None):
    n_look = len(cfg.look_around)
    lx, ly = cfg.lat_shape
    eps = jnp.asarray(eps, jnp.float32)
    st, free, pos, heading, pitch = perceive(state, obs, cfg)
    traj = st.traj.at[st.step].set(obs.pose.astype(jnp.float32), mode="drop")
    g = st.goal
    at_goal = st.has_goal & (pos == g[:2]).all() & ((g[2] < 0) | (g[2] == heading))
    gap = (pos - st.last_sweep).astype(jnp.float32)
    spacing = cfg.sweep_spacing / (cfg.lattice.stride * cfg.map.cell_size)
    sweep = (at_goal & (jnp.sum(gap * gap) >= spacing**2 - 1e-6)) | (st.step == 0)
    look_idx = jnp.where(sweep, 0, jnp.where(at_goal, n_look, st.look_idx))
    looking = look_idx < n_look
    value, blk_mo, floor = _targets(st.map, st.attempts, eps, cfg)
    attempts = st.attempts
    d_from = reach_from(free, pos, heading, cfg)
    key = st.key
    if coverage:
        here = jnp.zeros((lx, ly), jnp.bool_).at[pos[0], pos[1]].set(True)
        reach_cell = (d_from < UNREACHABLE).any(-1) & free & ~here
        cand = reach_cell & ~jnp.isfinite(blk_mo)
        if cfg.coverage_wander:
            cand = jnp.where(cand.any(), cand, reach_cell & floor)
        key, sub = jax.random.split(key)
        util = jnp.where(cand, jax.random.uniform(sub, (lx, ly)), -1.0)
        flat = jnp.argmax(util.ravel())
        best = jnp.stack([flat // ly, flat % ly, -1]).astype(jnp.int32)
        useful = cand[g[0], g[1]]
    else:
        at_wp = (look_idx <= n_look) & (pitch == cfg.walk_pitch_idx)
        attempts = jnp.where(
            at_wp, _count_attempts(attempts, value, pos, heading, eps, cfg), attempts
        )
        value = jnp.where(attempts < cfg.max_attempts, value, 0.0)
        if prior is not None:  # semantic search: the same targets, ranked by the prior
            level = jnp.floor(jnp.clip(prior(st.map), 0.0, 1.0) * SEMANTIC_LEVELS)
            value = jnp.where(value > 0, cfg.score_bin * (1.0 + level), 0.0)
        cand, util = _car_candidates(value, floor, free, d_from, eps, cfg)
        flat = jnp.argmax(util.ravel())
        best = jnp.stack([flat // (4 * ly), (flat // 4) % ly, flat % 4]).astype(jnp.int32)
        useful = cand[g[0], g[1], jnp.maximum(g[2], 0)]
    goal_ok = st.has_goal & ~at_goal & useful & (st.goal_steps < cfg.goal_patience)
    pick = ~goal_ok & ~looking
    goal = jnp.where(pick, best, g)
    has_goal = jnp.where(pick, cand.any(), goal_ok)
    goal_mask = jnp.zeros((lx, ly), jnp.bool_).at[goal[0], goal[1]].set(True)[..., None]
    goal_mask = goal_mask & ((goal[2] < 0) | (jnp.arange(4) == goal[2]))
    nav = nav_action(free, goal_mask, pos, heading, cfg)
    look_act = jnp.asarray(cfg.look_around + (A.DONE,), jnp.int32)[jnp.minimum(look_idx, n_look)]
    fix = pitch != cfg.walk_pitch_idx
    action = jnp.where(has_goal, nav, A.DONE)
    action = jnp.where(
        looking, look_act, jnp.where(fix, pitch_action(pitch, cfg.walk_pitch_idx), action)
    )
    limit = cfg.budget if budget is None else jnp.minimum(budget, cfg.budget)
    action = jnp.where(st.step >= limit, A.DONE, action).astype(jnp.int32)
    new = st._replace(
        attempts=attempts,
        step=st.step + 1,
        last_action=action,
        done=action == A.DONE,
        goal=goal,
        has_goal=has_goal,
        goal_steps=jnp.where(pick, 0, st.goal_steps + 1),
        look_idx=jnp.minimum(look_idx + 1, n_look + 1),
        last_sweep=jnp.where(sweep, pos, st.last_sweep),
        traj=traj,
        traj_len=jnp.minimum(st.step + 1, cfg.walk_capacity),
        key=key,
    )
    return idle(state, new, action)


def explore_step(
    state: AgentState, obs, params: ExploreParams, cfg: ExploreConfig
) -> tuple[AgentState, Array]:
    """One closer-aligned walkthrough step.

    Args:
      state: ``AgentState``; obs: CONVENTIONS observation (depth (H, W), pose (5,),
        action_success, ...); params: traced ``ExploreParams``; cfg: static config.

    Returns:
      ``(state, action_id)``, () int32 (``DONE`` once finished, and after).
    """
    return _walk_step(state, obs, params.epsilon_d, cfg, coverage=False, budget=params.budget)


def coverage_step(
    state: AgentState, obs, params: ExploreParams, cfg: ExploreConfig
) -> tuple[AgentState, Array]:
    """One coverage-baseline step (seeded random targets); as ``explore_step``."""
    return _walk_step(state, obs, params.epsilon_d, cfg, coverage=True, budget=params.budget)


def semantic_step(
    state: AgentState, obs, params: ExploreParams, cfg: ExploreConfig, prior
) -> tuple[AgentState, Array]:
    """One semantic-search walkthrough step (after MaSS, Trabucco et al. 2022): the targets of
    ``explore_step`` (blocks not yet seen within ``epsilon_d``, frontiers), each worth its
    prior, ``prior(map) -> (Lx, Ly)`` in [0, 1] (e.g. ``cavr_jax.semantic.object_prior``: a
    network's probability that an object lies there), binned in tenths; the pose whose view
    wedge holds the highest bin wins, ties to the shortest path. As ``explore_step``
    otherwise."""
    return _walk_step(state, obs, params.epsilon_d, cfg, coverage=False, budget=params.budget,
                      prior=prior)


def pending_targets(state: AgentState, params: ExploreParams, cfg: ExploreConfig) -> Array:
    """int32 number of candidate waypoint poses left (0 means nothing above epsilon_d)."""
    eps = jnp.asarray(params.epsilon_d, jnp.float32)
    free = lattice_free_from_obstacles(state.map.obstacle, cfg.lattice) & ~state.blocked
    pos, heading, _ = lattice_pose(state.traj[jnp.clip(state.traj_len - 1, 0)], cfg)
    value, _, floor = _targets(state.map, state.attempts, eps, cfg)
    cand, _ = _car_candidates(value, floor, free, reach_from(free, pos, heading, cfg), eps, cfg)
    return jnp.sum(cand, dtype=jnp.int32)
