"""Batched shortest paths on the agent's lattice (positions x 4 headings).

State graph (one room; ``jax.vmap`` for a batch):

- states ``(a, b, h)``: lattice position ``(a, b)`` in ``[0, Lx) x [0, Ly)`` and heading
  ``h`` in {0: +x, 1: +y, 2: -x, 3: -y} (heading ``h`` is yaw ``h * 90 deg``);
- ``MOVE_AHEAD`` (cost 1): to ``(a, b) + DELTAS[h]``, allowed iff that cell is inside the
  lattice and free. The source need not be free, so an agent whose own cell got marked
  blocked (map noise next to a wall) can still leave it; blocked cells are never entered;
- ``ROTATE_LEFT`` (cost 1): ``h -> (h + 1) % 4``; ``ROTATE_RIGHT`` (cost 1): ``h -> (h - 1) % 4``.

``distance_to_goals`` is a fixed-iteration Bellman-Ford relaxation backward from the goals.
One round = rotation closure (``min(D, 1 + D[h+-1], 2 + D[h+2])``) followed by an exact
straight-line sweep per heading (a min-plus ``lax.associative_scan`` along the heading's
axis, segmented by blocked cells). After ``k`` rounds every state with an optimal path of at
most ``k`` maximal straight runs has its exact cost-to-go, so ``num_iters`` bounds the number
of turns rather than the path length (``is_converged`` checks a result).

Lattice and map: lattice index ``(a, b)`` is map cell ``offset + stride * (a, b)``; a lattice
cell is free iff no obstacle cell's centre lies within ``agent_radius`` of its centre
(a dilation of the obstacle map by a disc, done as a strided convolution).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from cavr_jax.mapping import MapConfig, cell_to_world

MOVE_AHEAD = 0
ROTATE_LEFT = 1
ROTATE_RIGHT = 2
NO_ACTION = 3  # at a goal, or no goal reachable
UNREACHABLE = 1e9  # finite sentinel cost-to-go
DELTAS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], np.int32)  # per heading


@dataclasses.dataclass(frozen=True)
class LatticeConfig:
    """Static lattice configuration (hashable).

    Attributes:
      stride: map cells per lattice step (0.25 m / 0.05 m = 5).
      offset: map cell index of lattice index 0 (both axes).
      agent_radius: footprint radius in metres.
      cell_size: map cell size in metres (must match ``MapConfig.cell_size``).
      border_blocked: treat cells beyond the map edge as obstacles in the dilation.
    """

    stride: int = 5
    offset: int = 0
    agent_radius: float = 0.2
    cell_size: float = 0.05
    border_blocked: bool = True


def lattice_shape(map_shape: tuple[int, int], cfg: LatticeConfig) -> tuple[int, int]:
    """``(Lx, Ly)``: number of lattice indices ``a`` with ``offset + stride * a < n``."""
    return tuple((n - 1 - cfg.offset) // cfg.stride + 1 for n in map_shape)


def footprint_kernel(cfg: LatticeConfig) -> np.ndarray:
    """(2k+1, 2k+1) bool disc: offsets whose cell centre is within ``agent_radius``."""
    k = math.floor(cfg.agent_radius / cfg.cell_size + 1e-6)
    d = np.arange(-k, k + 1)
    r2 = (d[:, None] ** 2 + d[None, :] ** 2) * cfg.cell_size**2
    return r2 <= cfg.agent_radius**2 + 1e-9


def lattice_free_from_obstacles(obstacle: Array, cfg: LatticeConfig) -> Array:
    """Free lattice cells: the agent disc around the cell holds no obstacle cell.

    Args:
      obstacle: (n_x, n_y) bool obstacle map (m_t).
      cfg: static lattice config.

    Returns:
      (Lx, Ly) bool.
    """
    kern = footprint_kernel(cfg)
    k = kern.shape[0] // 2
    x = obstacle.astype(jnp.float32)
    x = jnp.pad(x, k, constant_values=1.0 if cfg.border_blocked else 0.0)
    x = x[cfg.offset :, cfg.offset :]
    hits = lax.conv_general_dilated(
        x[None, None],
        jnp.asarray(kern, jnp.float32)[None, None],
        window_strides=(cfg.stride, cfg.stride),
        padding="VALID",
    )[0, 0]
    lx, ly = lattice_shape(obstacle.shape, cfg)
    return hits[:lx, :ly] < 0.5


def lattice_to_cell(idx: Array, cfg: LatticeConfig) -> Array:
    """(..., 2) lattice indices -> (..., 2) int32 map cells."""
    return cfg.offset + cfg.stride * idx.astype(jnp.int32)


def lattice_to_world(idx: Array, map_cfg: MapConfig, cfg: LatticeConfig) -> Array:
    """(..., 2) lattice indices -> (..., 2) float32 world x, y (map cell centres)."""
    return cell_to_world(lattice_to_cell(idx, cfg), map_cfg)


def world_to_lattice(xy: Array, map_cfg: MapConfig, cfg: LatticeConfig) -> Array:
    """(..., 2) world x, y -> (..., 2) int32 nearest lattice index (not clipped)."""
    origin = jnp.asarray(map_cfg.origin, jnp.float32)
    u = (xy[..., :2].astype(jnp.float32) - origin) / map_cfg.cell_size - 0.5
    return jnp.round((u - cfg.offset) / cfg.stride).astype(jnp.int32)


def yaw_to_heading(yaw: Array) -> Array:
    """Yaw (radians) -> int32 heading in {0, 1, 2, 3}, rounded to the nearest 90 deg."""
    return jnp.mod(jnp.round(yaw / (jnp.pi / 2)), 4).astype(jnp.int32)


def _combine(left, right):
    """Compose min-plus maps ``v -> min(a, c + v)``: ``right`` applied after ``left``."""
    a_l, c_l = left
    a_r, c_r = right
    return jnp.minimum(a_r, c_r + a_l), jnp.minimum(c_r + c_l, UNREACHABLE)


def _sweep(dist: Array, free: Array, enter: Array | None = None) -> Array:
    """Exact straight-run relaxation ``D(p,h) = min_k sum(enter) + D(p + k d_h, h)`` per
    heading (``enter``: the cost of moving into each cell, 1 by default).

    The headings share scans: the ones that look ahead (+x, +y) are flipped, which is what
    ``associative_scan(reverse=True)`` does inside, and on a square lattice the y headings
    are transposed, so one scan does all four (else one for x and one for y); the result is
    the four separate scans' bit for bit, in a quarter (a half) of the operations."""
    big = jnp.float32(UNREACHABLE)
    cost = jnp.where(free, 1.0 if enter is None else enter, big).astype(jnp.float32)
    f_next_x = jnp.pad(cost[1:, :], ((0, 1), (0, 0)), constant_values=big)  # cost[a+1, b]
    f_prev_x = jnp.pad(cost[:-1, :], ((1, 0), (0, 0)), constant_values=big)  # cost[a-1, b]
    f_next_y = jnp.pad(cost[:, 1:], ((0, 0), (0, 1)), constant_values=big)
    f_prev_y = jnp.pad(cost[:, :-1], ((0, 0), (1, 0)), constant_values=big)
    # (heading, its entry costs, the axis it moves along, whether it is flipped)
    specs = ((0, f_next_x, 0, True), (1, f_next_y, 1, True), (2, f_prev_x, 0, False),
             (3, f_prev_y, 1, False))
    square = dist.shape[0] == dist.shape[1]

    def to_x(x, axis, flip):  # the heading's run forward, along axis 0 when square
        x = jnp.swapaxes(x, 0, 1) if axis == 1 and square else x
        return lax.rev(x, (0 if square else axis,)) if flip else x

    def from_x(x, axis, flip):
        x = lax.rev(x, (0 if square else axis,)) if flip else x
        return jnp.swapaxes(x, 0, 1) if axis == 1 and square else x

    groups = [specs] if square else [[s for s in specs if s[2] == ax] for ax in (0, 1)]
    out = {}
    for group in groups:
        axis = 0 if square else group[0][2]
        d = jnp.stack([to_x(dist[..., h], ax, flip) for h, _, ax, flip in group])
        c = jnp.stack([to_x(cst, ax, flip) for _, cst, ax, flip in group])
        a, _ = lax.associative_scan(_combine, (d, c), axis=axis + 1)
        for k, (h, _, ax, flip) in enumerate(group):
            out[h] = from_x(a[k], ax, flip)
    return jnp.stack([out[h] for h in range(4)], axis=-1)


def _rotations(dist: Array) -> Array:
    """Rotation closure: ``min(D, 1 + D[h+1], 1 + D[h-1], 2 + D[h+2])``."""
    left = jnp.roll(dist, -1, axis=-1)  # D[..., (h + 1) % 4]
    right = jnp.roll(dist, 1, axis=-1)  # D[..., (h - 1) % 4]
    back = jnp.roll(dist, 2, axis=-1)
    return jnp.minimum(jnp.minimum(dist, 1.0 + jnp.minimum(left, right)), 2.0 + back)


def bellman_round(dist: Array, free_lattice: Array, enter: Array | None = None) -> Array:
    """One relaxation round (rotation closure, then straight sweeps); (Lx, Ly, 4) -> same.
    ``enter`` (Lx, Ly): the cost of a move into each free cell (default 1)."""
    d = _sweep(_rotations(dist), free_lattice, enter)
    return jnp.minimum(d, UNREACHABLE)


def _goal_states(goal_mask: Array) -> Array:
    if goal_mask.ndim == 2:
        return jnp.broadcast_to(goal_mask[..., None], goal_mask.shape + (4,))
    return goal_mask


def distance_to_goals(free_lattice: Array, goal_mask: Array, num_iters: int) -> Array:
    """Cost-to-go of every state to the nearest goal state.

    Args:
      free_lattice: (Lx, Ly) bool free lattice cells.
      goal_mask: (Lx, Ly, 4) bool goal states, or (Lx, Ly) bool (any heading). Goal states
        need not be free (a blocked goal has cost 0 but is never entered): AND with
        ``free_lattice`` to exclude them.
      num_iters: static number of relaxation rounds (bounds the turns of a path).

    Returns:
      (Lx, Ly, 4) float32 cost-to-go; ``UNREACHABLE`` (1e9) where no goal is reached.
    """
    goal = _goal_states(goal_mask)
    return distance_from_costs(free_lattice, jnp.where(goal, 0.0, UNREACHABLE), num_iters)


def distance_from_costs(free_lattice: Array, goal_cost: Array, num_iters: int,
                        enter: Array | None = None) -> Array:
    """Cost-to-go when goal state s costs ``goal_cost[s]`` to end at (``UNREACHABLE``: not a
    goal): ``distance_to_goals`` with a price on each goal, and on moving into each cell
    (``enter`` (Lx, Ly), default 1). (Lx, Ly, 4) -> (Lx, Ly, 4)."""
    d0 = jnp.asarray(goal_cost, jnp.float32)
    return lax.fori_loop(0, num_iters, lambda _, d: bellman_round(d, free_lattice, enter), d0)


def is_converged(dist: Array, free_lattice: Array) -> Array:
    """Scalar bool: one more round changes nothing (then ``dist`` is exact)."""
    return jnp.all(bellman_round(dist, free_lattice) == dist)


def _ahead(pos: Array, heading: Array, shape: tuple[int, int]) -> tuple[Array, Array]:
    nxt = pos.astype(jnp.int32) + jnp.asarray(DELTAS)[heading]
    inside = (nxt >= 0).all() & (nxt[0] < shape[0]) & (nxt[1] < shape[1])
    return nxt, inside


def next_action(dist: Array, free_lattice: Array, pos: Array, heading: Array,
                enter: Array | None = None) -> Array:
    """Greedy action descending the cost-to-go.

    Candidates are ``1 + D(successor)`` for MOVE_AHEAD (only into a free cell inside the
    lattice; ``enter[successor]`` instead of 1 when the costs of moves were given),
    ROTATE_LEFT, ROTATE_RIGHT; ties go in that order (move first, then left).

    Args:
      dist: (Lx, Ly, 4) cost-to-go from ``distance_to_goals``.
      free_lattice: (Lx, Ly) bool, the lattice ``dist`` was computed on.
      pos: (2,) int lattice position.
      heading: int heading.

    Returns:
      int32 action; ``NO_ACTION`` at a goal (cost 0) or when no goal is reachable.
    """
    heading = jnp.asarray(heading, jnp.int32)
    nxt, inside = _ahead(pos, heading, free_lattice.shape)
    safe = jnp.clip(nxt, 0, jnp.asarray(free_lattice.shape) - 1)
    can_move = inside & free_lattice[safe[0], safe[1]]
    step = 1.0 if enter is None else enter[safe[0], safe[1]]
    c_move = jnp.where(can_move, step + dist[safe[0], safe[1], heading], jnp.inf)
    c_left = 1.0 + dist[pos[0], pos[1], (heading + 1) % 4]
    c_right = 1.0 + dist[pos[0], pos[1], (heading + 3) % 4]
    costs = jnp.stack([c_move, c_left, c_right])
    best = jnp.argmin(costs).astype(jnp.int32)  # first minimum: the documented tie order
    here = dist[pos[0], pos[1], heading]
    stop = (here <= 0.0) | (here >= UNREACHABLE) | (costs[best] >= UNREACHABLE)
    return jnp.where(stop, NO_ACTION, best)


def step_lattice(
    free_lattice: Array, pos: Array, heading: Array, action: Array
) -> tuple[Array, Array, Array]:
    """Apply an action on the lattice graph (a planner-side model of the motion).

    Args:
      free_lattice: (Lx, Ly) bool.
      pos: (2,) int32 position; heading: int32 heading; action: int32 action.

    Returns:
      ``(pos, heading, blocked)``: new state and whether a MOVE_AHEAD was refused.
    """
    heading = jnp.asarray(heading, jnp.int32)
    nxt, inside = _ahead(pos, heading, free_lattice.shape)
    safe = jnp.clip(nxt, 0, jnp.asarray(free_lattice.shape) - 1)
    is_move = action == MOVE_AHEAD
    ok = inside & free_lattice[safe[0], safe[1]]
    new_pos = jnp.where(is_move & ok, nxt, pos.astype(jnp.int32))
    turn = jnp.where(action == ROTATE_LEFT, 1, jnp.where(action == ROTATE_RIGHT, 3, 0))
    return new_pos, (heading + turn) % 4, is_move & ~ok


def mark_blocked(free_lattice: Array, pos: Array, heading: Array) -> Array:
    """After a failed MOVE_AHEAD: the cell ahead becomes blocked (no-op outside the lattice).

    Args:
      free_lattice: (Lx, Ly) bool.
      pos: (2,) int position; heading: int heading.

    Returns:
      (Lx, Ly) bool.
    """
    nxt, inside = _ahead(pos, jnp.asarray(heading, jnp.int32), free_lattice.shape)
    lx, ly = free_lattice.shape
    i = jnp.where(inside, nxt[0], lx)  # positive out-of-bounds + drop: never wraps
    j = jnp.where(inside, nxt[1], ly)
    return free_lattice.at[i, j].set(False, mode="drop")
