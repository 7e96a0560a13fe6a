"""Host-side navigation lattice: where the agent's disc fits and what it can reach.

Agent positions lie on a 0.25 m lattice aligned with the world axes (x = 0.25 i, y = 0.25 j).
Used by the generator (start poses, rejection of tasks whose changes cannot be seen) and by the
evaluation's ground-truth walkthrough metrics; the agent builds its own map from observations.
"""

from __future__ import annotations

import collections

import numpy as np

LATTICE = 0.25
AGENT_RADIUS = 0.2
CAMERA_HEIGHT = 1.5


def lattice_points(bounds: np.ndarray):
    """Lattice coordinates covering (x0, y0, x1, y1): returns (xs, ys) 1-D arrays."""
    i0, j0 = int(np.floor(bounds[0] / LATTICE)), int(np.floor(bounds[1] / LATTICE))
    i1, j1 = int(np.ceil(bounds[2] / LATTICE)), int(np.ceil(bounds[3] / LATTICE))
    return np.arange(i0, i1 + 1) * LATTICE, np.arange(j0, j1 + 1) * LATTICE


def disc_hits_rects(px: np.ndarray, py: np.ndarray, rects: np.ndarray, radius: float):
    """(X, Y) grid of disc centres vs (K, 4) rectangles -> (X, Y) bool, any overlap."""
    if len(rects) == 0:
        return np.zeros((len(px), len(py)), bool)
    x = px[:, None, None]
    y = py[None, :, None]
    dx = np.maximum(np.maximum(rects[:, 0] - x, 0), x - rects[:, 2])
    dy = np.maximum(np.maximum(rects[:, 1] - y, 0), y - rects[:, 3])
    return ((dx * dx + dy * dy) < radius * radius).any(-1)


def free_lattice(plan, obstacle_rects: np.ndarray, radius: float = AGENT_RADIUS):
    """Lattice cells where the agent disc is inside the plan and touches no obstacle.

    Returns:
      (xs, ys, free) with free of shape (len(xs), len(ys)).
    """
    xs, ys = lattice_points(plan.bounds())
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)
    inside = plan.contains(grid)
    walls = np.concatenate([plan.walls[:, 0, :2] - plan.walls[:, 1, :2],
                            plan.walls[:, 0, :2] + plan.walls[:, 1, :2]], -1)
    rects = np.concatenate([walls, obstacle_rects.reshape(-1, 4)], 0)
    return xs, ys, inside & ~disc_hits_rects(xs, ys, rects, radius)


def flood_fill(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """4-connected cells reachable from `start` over `free` (bool array like `free`)."""
    seen = np.zeros_like(free)
    if not free[start]:
        return seen
    queue = collections.deque([start])
    seen[start] = True
    nx, ny = free.shape
    while queue:
        i, j = queue.popleft()
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            a, b = i + di, j + dj
            if 0 <= a < nx and 0 <= b < ny and free[a, b] and not seen[a, b]:
                seen[a, b] = True
                queue.append((a, b))
    return seen


def largest_component(free: np.ndarray) -> np.ndarray:
    """The largest 4-connected component of `free`."""
    best = np.zeros_like(free)
    left = free.copy()
    while left.any():
        start = tuple(np.argwhere(left)[0])
        comp = flood_fill(left, start)
        left &= ~comp
        if comp.sum() > best.sum():
            best = comp
    return best
