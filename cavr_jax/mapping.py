"""2D maps built from depth frames: obstacle map m_t and observation distance map m_o.

The grid covers ``[x0, x0 + n_x * cell) x [y0, y0 + n_y * cell)`` in world metres; cell
``(i, j)`` is the square whose lower-left corner is ``(x0 + i * cell, y0 + j * cell)`` (so
``origin`` is the *corner* of cell (0, 0); ``cell_to_world`` returns cell centres). Axis 0
of every map is x, axis 1 is y.

Per valid pixel (``0 < depth < min(config.max_range, intr.max_range)``) the back-projected
world point ``p`` falls in one cell; points outside the grid are dropped, never wrapped.

- ``explored_free``: some point with ``p_z <= floor_margin`` (floor) fell in the cell.
- ``obstacle`` (m_t): some point with ``floor_margin < p_z <= agent_height`` fell in it.
- ``observation_distance`` (m_o): the minimum over every point with
  ``p_z <= observe_height`` that fell in the cell of the observation distance, which is
  the *horizontal* camera-to-point distance ``|p_xy - cam_xy|`` by default
  (``distance="horizontal"``) or the 3D distance, i.e. the ray depth (``distance="3d"``).
  ``+inf`` means never seen. Horizontal is the default because the camera is 1.5 m above
  the floor: with the 3D distance no floor cell could be seen from under
  ``epsilon_d = 1.5 m``.

Memory per room (the ``MapState`` arrays): ``n_x * n_y * (1 + 1 + 4)`` bytes
(obstacle bool, explored_free bool, m_o float32), e.g. 240 KB for a 10 m x 10 m map at
0.05 m (200 x 200 cells); see ``map_memory_bytes``. One update also holds transient
``H * W`` points (about ``H * W * 24`` bytes).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from cavr_jax.geometry import Intrinsics, depth_to_world, valid_depth


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Static map configuration (hashable).

    Attributes:
      cell_size: cell edge in metres.
      shape: ``(n_x, n_y)`` cells.
      origin: ``(x0, y0)`` world position of the lower-left corner of cell (0, 0).
      floor_margin: points with ``z <= floor_margin`` are floor.
      agent_height: points with ``z > agent_height`` are not obstacles.
      observe_height: points with ``z > observe_height`` do not update m_o.
      max_range: depths at or beyond this are ignored (also capped by the sensor's
        ``Intrinsics.max_range``).
      distance: ``"horizontal"`` or ``"3d"``, the distance m_o records.
    """

    cell_size: float = 0.05
    shape: tuple[int, int] = (200, 200)
    origin: tuple[float, float] = (0.0, 0.0)
    floor_margin: float = 0.05
    agent_height: float = 1.6
    observe_height: float = 2.0
    max_range: float = 20.0
    distance: str = "horizontal"

    def __post_init__(self):
        if self.distance not in ("horizontal", "3d"):
            raise ValueError(f"distance must be 'horizontal' or '3d', got {self.distance!r}")


class MapState(NamedTuple):
    """Per-room map (a pytree; add a leading batch axis with ``jax.vmap``).

    Attributes:
      obstacle: (n_x, n_y) bool, m_t.
      explored_free: (n_x, n_y) bool, floor seen.
      observation_distance: (n_x, n_y) float32, m_o, ``+inf`` = never seen.
    """

    obstacle: Array
    explored_free: Array
    observation_distance: Array


def map_memory_bytes(config: MapConfig) -> int:
    """Bytes of one room's ``MapState``: ``6 * n_x * n_y``."""
    n_x, n_y = config.shape
    return n_x * n_y * (1 + 1 + 4)


def init_map(config: MapConfig) -> MapState:
    """Empty map: nothing seen, no obstacle, m_o = +inf."""
    shape = tuple(config.shape)
    return MapState(
        obstacle=jnp.zeros(shape, jnp.bool_),
        explored_free=jnp.zeros(shape, jnp.bool_),
        observation_distance=jnp.full(shape, jnp.inf, jnp.float32),
    )


def world_to_cell(xy: Array, config: MapConfig) -> Array:
    """Cell index of world positions (may be outside the grid; see ``in_grid``).

    Args:
      xy: (..., 2) world x, y (extra trailing components are ignored if (..., 3)).
      config: static map config.

    Returns:
      (..., 2) int32 ``floor((xy - origin) / cell_size)``.
    """
    origin = jnp.asarray(config.origin, jnp.float32)
    rel = (xy[..., :2].astype(jnp.float32) - origin) / jnp.float32(config.cell_size)
    return jnp.floor(rel).astype(jnp.int32)


def cell_to_world(cell: Array, config: MapConfig) -> Array:
    """World position of cell centres.

    Args:
      cell: (..., 2) integer cell indices.
      config: static map config.

    Returns:
      (..., 2) float32 ``origin + (cell + 0.5) * cell_size``.
    """
    origin = jnp.asarray(config.origin, jnp.float32)
    return origin + (cell.astype(jnp.float32) + 0.5) * jnp.float32(config.cell_size)


def in_grid(cell: Array, config: MapConfig) -> Array:
    """(..., 2) int cells -> (...) bool, inside ``[0, n_x) x [0, n_y)``."""
    n_x, n_y = config.shape
    return (cell[..., 0] >= 0) & (cell[..., 0] < n_x) & (cell[..., 1] >= 0) & (cell[..., 1] < n_y)


def accumulate_points(
    state: MapState, points: Array, dist: Array, valid: Array, config: MapConfig
) -> MapState:
    """Fold world points into the maps (scatter-max for m_t / floor, scatter-min for m_o).

    Args:
      state: current map.
      points: (..., 3) world points.
      dist: (...) observation distance of each point.
      valid: (...) bool, points to use at all.
      config: static map config.

    Returns:
      Updated ``MapState``. Invalid or out-of-grid points are dropped.
    """
    n_x, n_y = config.shape
    n_cells = n_x * n_y
    pts = points.reshape(-1, 3).astype(jnp.float32)
    d = dist.reshape(-1).astype(jnp.float32)
    ok = valid.reshape(-1) & jnp.isfinite(pts).all(axis=-1)
    cell = world_to_cell(pts, config)
    ok = ok & in_grid(cell, config)
    flat = cell[:, 0] * n_y + cell[:, 1]
    z = pts[:, 2]

    def idx(mask: Array) -> Array:
        # Positive out-of-bounds index + mode="drop": masked points are dropped, never wrapped.
        return jnp.where(mask, flat, n_cells)

    is_floor = ok & (z <= config.floor_margin)
    is_obst = ok & (z > config.floor_margin) & (z <= config.agent_height)
    is_obs = ok & (z <= config.observe_height)
    obstacle = state.obstacle.reshape(-1).at[idx(is_obst)].max(True, mode="drop")
    free = state.explored_free.reshape(-1).at[idx(is_floor)].max(True, mode="drop")
    m_o = state.observation_distance.reshape(-1).at[idx(is_obs)].min(d, mode="drop")
    shape = tuple(config.shape)
    return MapState(obstacle.reshape(shape), free.reshape(shape), m_o.reshape(shape))


def observation_distance_of(points: Array, depth: Array, pose: Array, config: MapConfig) -> Array:
    """Distance each point is observed from, per ``config.distance``.

    Args:
      points: (H, W, 3) world points.
      depth: (H, W) ray depth (the 3D distance).
      pose: (5,) camera pose.
      config: static map config.

    Returns:
      (H, W) float32.
    """
    if config.distance == "3d":
        return depth.astype(jnp.float32)
    delta = points[..., :2] - pose[:2].astype(jnp.float32)
    return jnp.sqrt(jnp.sum(delta * delta, axis=-1))


def update_map(
    state: MapState, depth: Array, pose: Array, intr: Intrinsics, config: MapConfig
) -> MapState:
    """Fold one depth frame into the maps.

    Args:
      state: current map.
      depth: (H, W) float32 ray depth.
      pose: (5,) camera pose ``(x, y, z, yaw, pitch)``.
      intr: static intrinsics.
      config: static map config.

    Returns:
      Updated ``MapState``.
    """
    points = depth_to_world(depth, pose, intr)
    valid = valid_depth(depth, min(config.max_range, intr.max_range))
    dist = observation_distance_of(points, depth, pose, config)
    return accumulate_points(state, points, dist, valid, config)


def seen_mask(state: MapState, epsilon_d: float | Array = jnp.inf) -> Array:
    """(n_x, n_y) bool: cells seen from at most ``epsilon_d`` (default: seen at all)."""
    m_o = state.observation_distance
    return jnp.isfinite(m_o) & (m_o <= epsilon_d)


def count_seen(
    state: MapState, epsilon_d: float | Array = jnp.inf, region: Array | None = None
) -> Array:
    """int32 number of cells seen from at most ``epsilon_d`` (within ``region`` if given)."""
    mask = seen_mask(state, epsilon_d)
    if region is not None:
        mask = mask & region
    return jnp.sum(mask, dtype=jnp.int32)


def known_free(state: MapState) -> Array:
    """(n_x, n_y) bool: floor seen and no obstacle seen."""
    return state.explored_free & ~state.obstacle
