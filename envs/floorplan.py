"""Floor plans: one room (rectangular or L-shaped) or an apartment of rooms joined by doorways.

Everything here is axis-aligned and host-side numpy. A floor plan is a list of rectangular
rooms (an L-shaped room is two rectangles with the same room id), wall boxes around them with
gaps for doorways, and the doorway rectangles that must stay clear of furniture.
"""

from __future__ import annotations

import dataclasses

import numpy as np

WALL_THICKNESS = 0.1
WALL_HEIGHT = 2.5
DOOR_WIDTH = 1.0


@dataclasses.dataclass
class FloorPlan:
    """Rooms, walls and doorways of one scene.

    Attributes:
      rects: (R, 4) floor rectangles (x0, y0, x1, y1); several may share a room id.
      rect_room: (R,) room id of each rectangle.
      walls: (K, 2, 3) wall boxes as (centre, half-extents), axis-aligned.
      doors: (D, 4) doorway rectangles on the floor that furniture must leave free.
      area: floor area in m^2.
    """

    rects: np.ndarray
    rect_room: np.ndarray
    walls: np.ndarray
    doors: np.ndarray
    area: float

    @property
    def num_rooms(self) -> int:
        return int(self.rect_room.max()) + 1

    def bounds(self) -> np.ndarray:
        """(x0, y0, x1, y1) of the whole plan."""
        return np.array([self.rects[:, 0].min(), self.rects[:, 1].min(),
                         self.rects[:, 2].max(), self.rects[:, 3].max()])

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) points -> bool, inside some floor rectangle."""
        x, y = xy[..., 0:1], xy[..., 1:2]
        r = self.rects
        inside = (x >= r[:, 0]) & (x <= r[:, 2]) & (y >= r[:, 1]) & (y <= r[:, 3])
        return inside.any(-1)


def _wall_box(a, b, axis, at, outward):
    """A wall along `axis` ('x' or 'y') from coordinate a to b, its inner face at `at`."""
    t = WALL_THICKNESS
    centre_n = at + outward * t / 2
    length = b - a
    if axis == "x":
        return np.array([[(a + b) / 2, centre_n, WALL_HEIGHT / 2],
                         [length / 2 + t, t / 2, WALL_HEIGHT / 2]])
    return np.array([[centre_n, (a + b) / 2, WALL_HEIGHT / 2],
                     [t / 2, length / 2 + t, WALL_HEIGHT / 2]])


def _boundary_edges(rects: np.ndarray, step: float = 0.05):
    """Boundary segments of a union of axis-aligned rectangles, merged, with outward normals."""
    xs = np.unique(np.round(np.concatenate([rects[:, 0], rects[:, 2]]), 6))
    ys = np.unique(np.round(np.concatenate([rects[:, 1], rects[:, 3]]), 6))
    union = FloorPlan(rects, np.zeros(len(rects), int), np.zeros((0, 2, 3)), np.zeros((0, 4)), 0)
    edges = []
    eps = 1e-3
    for y in ys:  # horizontal edges
        segs = np.arange(xs[0], xs[-1], step) + step / 2
        pts_lo = np.stack([segs, np.full_like(segs, y - eps)], -1)
        pts_hi = np.stack([segs, np.full_like(segs, y + eps)], -1)
        lo_in, hi_in = union.contains(pts_lo), union.contains(pts_hi)
        for flag, outward in ((lo_in & ~hi_in, +1), (~lo_in & hi_in, -1)):
            edges += [("x", a, b, y, outward) for a, b in _runs(segs, flag, step)]
    for x in xs:  # vertical edges
        segs = np.arange(ys[0], ys[-1], step) + step / 2
        pts_lo = np.stack([np.full_like(segs, x - eps), segs], -1)
        pts_hi = np.stack([np.full_like(segs, x + eps), segs], -1)
        lo_in, hi_in = union.contains(pts_lo), union.contains(pts_hi)
        for flag, outward in ((lo_in & ~hi_in, +1), (~lo_in & hi_in, -1)):
            edges += [("y", a, b, x, outward) for a, b in _runs(segs, flag, step)]
    return edges


def _runs(centres, flag, step):
    runs, start = [], None
    for c, f in zip(centres, flag):
        if f and start is None:
            start = c - step / 2
        if not f and start is not None:
            runs.append((round(start, 6), round(c - step / 2, 6)))
            start = None
    if start is not None:
        runs.append((round(start, 6), round(centres[-1] + step / 2, 6)))
    return runs


def _snap(v, q=0.25):
    return float(np.round(v / q) * q)


def roomr_floorplan(rng: np.random.Generator) -> FloorPlan:
    """One room of about 9-60 m^2 (most under 40), rectangular or L-shaped."""
    area = 9.0 + 51.0 * rng.beta(1.5, 2.8)
    l_shaped = rng.uniform() < 0.3
    cut = rng.uniform(0.15, 0.3) if l_shaped else 0.0
    box_area = area / (1.0 - cut)
    aspect = rng.uniform(1.0, 1.7)
    w = _snap(np.sqrt(box_area * aspect))
    h = _snap(max(box_area / w, 2.5))
    if l_shaped:
        cw = _snap(w * np.sqrt(cut) * rng.uniform(0.9, 1.1))
        ch = _snap(cut * w * h / max(cw, 0.25))
        cw, ch = min(max(cw, 1.0), w - 2.0), min(max(ch, 1.0), h - 2.0)
        rects = np.array([[0, 0, w, h - ch], [0, h - ch, w - cw, h]], float)
    else:
        rects = np.array([[0, 0, w, h]], float)
    return _finish(rects, np.zeros(len(rects), int), splits=[])


def mrmir_floorplan(rng: np.random.Generator) -> FloorPlan:
    """An apartment of 2-8 rectangular rooms from a recursive split, joined by doorways."""
    num_rooms = int(rng.integers(2, 9))
    per_room = float(np.exp(rng.uniform(np.log(3.2), np.log(45.0))))
    total = per_room * num_rooms
    aspect = rng.uniform(1.0, 1.6)
    w = _snap(max(np.sqrt(total * aspect), 2.0))
    h = _snap(max(total / w, 2.0))
    rooms = [np.array([0.0, 0.0, w, h])]
    splits = []
    while len(rooms) < num_rooms:
        sizes = [max(r[2] - r[0], r[3] - r[1]) for r in rooms]
        i = int(np.argmax(sizes))
        r = rooms.pop(i)
        rw, rh = r[2] - r[0], r[3] - r[1]
        vertical = rw >= rh
        span = rw if vertical else rh
        if span < 2.5:
            rooms.insert(i, r)
            break
        at = _snap((r[0] if vertical else r[1]) + span * rng.uniform(0.35, 0.65))
        if vertical:
            a, b = np.array([r[0], r[1], at, r[3]]), np.array([at, r[1], r[2], r[3]])
            splits.append(("y", r[1], r[3], at))
        else:
            a, b = np.array([r[0], r[1], r[2], at]), np.array([r[0], at, r[2], r[3]])
            splits.append(("x", r[0], r[2], at))
        rooms += [a, b]
    rects = np.stack(rooms)
    plan = _finish(rects, np.arange(len(rects)), splits, rng)
    return plan


def _finish(rects, rect_room, splits, rng=None) -> FloorPlan:
    walls = [_wall_box(a, b, axis, at, out) for axis, a, b, at, out in _boundary_edges(rects)]
    doors = []
    for axis, a, b, at in splits:  # interior wall with one doorway
        length = b - a
        d0 = a + _snap(rng.uniform(0.2, max(length - DOOR_WIDTH - 0.2, 0.21)))
        d1 = min(d0 + DOOR_WIDTH, b - 0.1)
        for s0, s1 in ((a, d0), (d1, b)):
            if s1 - s0 > 0.05:
                walls.append(_interior_wall(axis, s0, s1, at))
        if axis == "x":
            doors.append([d0, at - 0.6, d1, at + 0.6])
        else:
            doors.append([at - 0.6, d0, at + 0.6, d1])
    area = float(np.sum((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])))
    return FloorPlan(rects=rects, rect_room=rect_room, walls=np.stack(walls),
                     doors=np.array(doors, float).reshape(-1, 4), area=area)


def _interior_wall(axis, a, b, at):
    t = WALL_THICKNESS / 2
    if axis == "x":
        return np.array([[(a + b) / 2, at, WALL_HEIGHT / 2], [(b - a) / 2, t / 2, WALL_HEIGHT / 2]])
    return np.array([[at, (a + b) / 2, WALL_HEIGHT / 2], [t / 2, (b - a) / 2, WALL_HEIGHT / 2]])
