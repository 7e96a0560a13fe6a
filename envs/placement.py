"""Resting poses on support surfaces: axis-aligned boxes, overlap tests, and free placements
(host numpy, shared by the scene generator and the task shuffle)."""

from __future__ import annotations

import numpy as np


def yaw_half_extents(half: np.ndarray, yaw: float) -> np.ndarray:
    """World AABB half-extents of an upright box with local half-extents `half` at `yaw`."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return np.array([c * half[0] + s * half[1], s * half[0] + c * half[1], half[2]])


def overlap(a, b, tol=1e-3):
    """Whether boxes a and b (lo, hi as 6-vectors) overlap by more than `tol`."""
    return bool(np.all(a[:3] < b[3:] - tol) and np.all(b[:3] < a[3:] - tol))


def aabb(centre, half):
    """(lo, hi) of a box as one 6-vector."""
    return np.concatenate([centre - half, centre + half])


def try_place(rng, inst, surface, aabbs, tries=8, near=None, radius=0.6):
    """A free resting pose for `inst` on `surface` against `aabbs`, or (None, None).

    With `near` (x, y), the pose is drawn within `radius` of it.
    """
    if 2 * inst.half_extents[2] > surface.clearance:
        return None, None
    for _ in range(tries):
        y = float(rng.uniform(0, 2 * np.pi))
        he = yaw_half_extents(inst.half_extents, y)
        r = surface.rect
        lo, hi = r[:2] + he[:2], r[2:] - he[:2]
        if np.any(lo > hi):
            continue
        if near is not None:
            lo, hi = np.maximum(lo, near - radius), np.minimum(hi, near + radius)
            if np.any(lo > hi):
                continue
        xy = rng.uniform(lo, hi)
        p = np.array([xy[0], xy[1], surface.z + inst.half_extents[2] + 0.002])
        box = aabb(p, he)
        if not any(overlap(box, a) for a in aabbs):
            return p, y
    return None, None


def place_on_surfaces(rng, inst, surfaces, candidates, weights, aabbs, attempts):
    """Up to `attempts` draws of a surface (`candidates` indices with `weights`) and a pose
    on it (`try_place`); the first free one is returned as (surface index, position, yaw)
    and its box appended to `aabbs`; None when every attempt fails."""
    for _ in range(attempts):
        k = int(candidates[int(rng.choice(len(candidates), p=weights))])
        p, y = try_place(rng, inst, surfaces[k], aabbs)
        if p is not None:
            aabbs.append(aabb(p, yaw_half_extents(inst.half_extents, y)))
            return k, p, y
    return None
