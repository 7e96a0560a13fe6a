"""Furniture: static boxes with support surfaces at several heights, and openable parts.

Pieces are built in a local frame (x along the wall, y from the wall into the room, z up)
and turned to the world by a multiple of 90 degrees, so every static box stays axis-aligned.
Openables are drawers (slide joints) and cabinet doors (hinge joints) on the front of a body.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SLIDE, HINGE = 0, 1


@dataclasses.dataclass
class Surface:
    """A rectangle objects can rest on: (x0, y0, x1, y1) at height z, free height above."""

    rect: np.ndarray
    z: float
    clearance: float
    room: int
    piece: int  # -1 for the floor
    inside: int = -1  # the piece's openable that closes this surface in (cupboards), or -1

    @property
    def area(self) -> float:
        """Of the rectangle (negative for an empty one)."""
        return (self.rect[2] - self.rect[0]) * (self.rect[3] - self.rect[1])


@dataclasses.dataclass
class Openable:
    """A drawer or a door. The body sits at `body_pos` turned by `yaw`; the joint moves it
    along/around its local axis (slide: +y; hinge: +z) by `openness * qmax`."""

    kind: int
    body_pos: np.ndarray
    yaw: float
    geom_pos: np.ndarray  # in the body frame
    geom_half: np.ndarray
    qmax: float
    rgba: np.ndarray
    piece: int


@dataclasses.dataclass
class Piece:
    boxes: list  # (centre, half) pairs, world frame, axis-aligned
    surfaces: list
    openables: list
    footprint: np.ndarray  # (x0, y0, x1, y1) incl. the space an open part sweeps
    colour: np.ndarray


class WallFrame:
    """Local-to-world map for a piece against a wall at `origin` facing `normal`."""

    def __init__(self, origin, normal):
        self.o = np.asarray(origin, float)
        self.y = np.asarray(normal, float)
        self.x = np.array([self.y[1], -self.y[0]])
        self.yaw = float(np.arctan2(self.y[1], self.y[0]) - np.pi / 2)

    def point(self, p):
        xy = self.o + p[0] * self.x + p[1] * self.y
        return np.array([xy[0], xy[1], p[2]])

    def box(self, c, h):
        swap = abs(self.x[0]) < 0.5
        half = np.array([h[1], h[0], h[2]]) if swap else np.array(h, float)
        return self.point(c), half

    def rect(self, x0, y0, x1, y1):
        a, b = self.point((x0, y0, 0)), self.point((x1, y1, 0))
        return np.array([min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1])])


def _wood(rng):
    base = np.array([0.55, 0.38, 0.22]) * rng.uniform(0.6, 1.3) + rng.normal(0, 0.05, 3)
    return np.clip(base, 0.05, 0.95)


def _surface(fr, x0, y0, x1, y1, z, clearance, room, margin=0.04):
    r = fr.rect(x0 + margin, y0 + margin, x1 - margin, y1 - margin)
    return Surface(r, float(z), float(clearance), room, -1)


def counter(rng, fr, room):
    w, d, h = rng.uniform(1.0, 2.4), rng.uniform(0.5, 0.65), rng.uniform(0.85, 0.95)
    boxes = [fr.box((0, d / 2, h / 2), (w / 2, d / 2, h / 2))]
    surf = [_surface(fr, -w / 2, 0, w / 2, d, h, 0.6, room)]
    return Piece(boxes, surf, [], fr.rect(-w / 2, 0, w / 2, d), _wood(rng))


def shelf(rng, fr, room):
    """An open shelf unit: two sides, a back, and plates at several heights."""
    w, d = rng.uniform(0.8, 1.6), rng.uniform(0.3, 0.4)
    levels = int(rng.integers(2, 4))
    gap = rng.uniform(0.35, 0.42)
    t = 0.02
    h = 0.05 + gap * levels + t
    boxes = [fr.box((-w / 2 + t, d / 2, h / 2), (t, d / 2, h / 2)),
             fr.box((w / 2 - t, d / 2, h / 2), (t, d / 2, h / 2)),
             fr.box((0, t, h / 2), (w / 2, t, h / 2))]
    surf = []
    for k in range(levels + 1):
        z0 = 0.05 + k * gap  # bottom of plate k
        boxes.append(fr.box((0, d / 2, z0 + t / 2), (w / 2 - 2 * t, d / 2, t / 2)))
        clearance = gap - t if k < levels else 0.5
        surf.append(_surface(fr, -w / 2 + 2 * t, 2 * t, w / 2 - 2 * t, d, z0 + t, clearance,
                             room))
    return Piece(boxes, surf, [], fr.rect(-w / 2, 0, w / 2, d), _wood(rng))


def bed(rng, fr, room):
    w, d, h = rng.uniform(1.0, 1.8), rng.uniform(1.9, 2.1), rng.uniform(0.45, 0.6)
    boxes = [fr.box((0, d / 2, h / 2), (w / 2, d / 2, h / 2)),
             fr.box((0, 0.04, 0.5), (w / 2, 0.04, 0.5))]
    surf = [_surface(fr, -w / 2, 0.15, w / 2, d, h, 0.8, room)]
    colour = np.clip(rng.uniform(0.3, 0.9, 3), 0, 1)
    return Piece(boxes, surf, [], fr.rect(-w / 2, 0, w / 2, d), colour)


def sofa(rng, fr, room):
    w, d = rng.uniform(1.4, 2.2), rng.uniform(0.8, 0.95)
    boxes = [fr.box((0, d / 2 + 0.1, 0.22), (w / 2, d / 2 - 0.1, 0.22)),
             fr.box((0, 0.1, 0.45), (w / 2, 0.1, 0.45))]
    surf = [_surface(fr, -w / 2, 0.2, w / 2, d, 0.44, 0.6, room)]
    colour = np.clip(rng.uniform(0.15, 0.8, 3), 0, 1)
    return Piece(boxes, surf, [], fr.rect(-w / 2, 0, w / 2, d), colour)


def dresser(rng, fr, room):
    """A body with 2-3 rows of drawers on its front."""
    w, d, h = rng.uniform(0.8, 1.4), rng.uniform(0.45, 0.55), rng.uniform(0.75, 1.0)
    rows = int(rng.integers(2, 4))
    boxes = [fr.box((0, d / 2, h / 2), (w / 2, d / 2, h / 2))]
    colour = _wood(rng)
    front = np.clip(colour * 1.25, 0, 1)
    drawers = []
    dh = (h - 0.1) / rows
    dd = 0.8 * d
    for k in range(rows):
        z = 0.05 + (k + 0.5) * dh
        body = fr.point((0, d + 0.015 - dd / 2, z))
        drawers.append(Openable(SLIDE, body, fr.yaw, np.zeros(3),
                                np.array([w / 2 - 0.04, dd / 2, dh / 2 - 0.015]), 0.75 * dd,
                                np.append(front, 1.0), -1))
    surf = [_surface(fr, -w / 2, 0, w / 2, d, h, 0.6, room)]
    return Piece(boxes, surf, drawers, fr.rect(-w / 2, 0, w / 2, d + 0.75 * dd), colour)


def cabinet(rng, fr, room):
    """A body with one door hinged on its left or right front edge."""
    w, d, h = rng.uniform(0.5, 0.9), rng.uniform(0.4, 0.6), rng.uniform(0.7, 1.0)
    boxes = [fr.box((0, d / 2, h / 2), (w / 2, d / 2, h / 2))]
    colour = _wood(rng)
    side = 1.0 if rng.uniform() < 0.5 else -1.0
    hinge = fr.point((side * w / 2, d + 0.012, 0.03))
    # Door panel in the body frame: extends from the hinge along -side x; hinge turns it out.
    door = Openable(HINGE, hinge, fr.yaw, np.array([-side * (w / 2 - 0.01), 0.0, (h - 0.06) / 2]),
                    np.array([w / 2 - 0.01, 0.01, (h - 0.06) / 2]), -side * 0.5 * np.pi,
                    np.append(np.clip(colour * 0.8, 0, 1), 1.0), -1)
    surf = [_surface(fr, -w / 2, 0, w / 2, d, h, 0.6, room)]
    return Piece(boxes, surf, [door], fr.rect(-w / 2, 0, w / 2, d + w), colour)


def desk(rng, fr, room):
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.55, 0.75), rng.uniform(0.72, 0.78)
    t = 0.03
    boxes = [fr.box((0, d / 2, h - t / 2), (w / 2, d / 2, t / 2)),
             fr.box((-w / 2 + t, d / 2, (h - t) / 2), (t, d / 2, (h - t) / 2)),
             fr.box((w / 2 - t, d / 2, (h - t) / 2), (t, d / 2, (h - t) / 2))]
    surf = [_surface(fr, -w / 2, 0, w / 2, d, h, 0.7, room)]
    return Piece(boxes, surf, [], fr.rect(-w / 2, 0, w / 2, d), _wood(rng))


def table(rng, centre, room, low=False):
    """A free-standing table (top and four legs); `low` makes a coffee table."""
    w, d = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0)
    h = rng.uniform(0.4, 0.5) if low else rng.uniform(0.72, 0.78)
    if rng.uniform() < 0.5:
        w, d = d, w
    t, leg = 0.03, 0.03
    cx, cy = centre
    boxes = [(np.array([cx, cy, h - t / 2]), np.array([w / 2, d / 2, t / 2]))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            boxes.append((np.array([cx + sx * (w / 2 - leg), cy + sy * (d / 2 - leg), (h - t) / 2]),
                          np.array([leg, leg, (h - t) / 2])))
    m = 0.04
    surf = [Surface(np.array([cx - w / 2 + m, cy - d / 2 + m, cx + w / 2 - m, cy + d / 2 - m]),
                    h, 0.8, room, -1)]
    return Piece(boxes, surf, [], np.array([cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2]),
                 _wood(rng))


def _door(fr, x_hinge, side, width, z0, height, y_front, colour):
    """A hinged door panel on a front at `y_front`, hinged at `x_hinge`, extending `width`
    along -side x and opening outwards by 90 degrees."""
    hinge = fr.point((x_hinge, y_front + 0.012, z0))
    return Openable(HINGE, hinge, fr.yaw, np.array([-side * width / 2, 0.0, height / 2]),
                    np.array([width / 2, 0.01, height / 2]), -side * 0.5 * np.pi,
                    np.append(colour, 1.0), -1)


def cupboard(rng, fr, room):
    """A hollow cupboard (hard level): sides, back, top, bottom and up to three inner shelves
    behind one or two hinged doors; its inner shelves are surfaces `inside` a door."""
    w, d = rng.uniform(0.6, 1.1), rng.uniform(0.42, 0.55)
    tall = rng.uniform() < 0.4
    h = rng.uniform(1.5, 1.9) if tall else rng.uniform(0.75, 0.95)
    t, base = 0.02, 0.07
    colour = _wood(rng)
    boxes = [fr.box((0, t / 2, h / 2), (w / 2, t / 2, h / 2)),
             fr.box((-w / 2 + t / 2, d / 2, h / 2), (t / 2, d / 2, h / 2)),
             fr.box((w / 2 - t / 2, d / 2, h / 2), (t / 2, d / 2, h / 2)),
             fr.box((0, d / 2, base / 2), (w / 2 - t, d / 2, base / 2)),
             fr.box((0, d / 2, h - t / 2), (w / 2 - t, d / 2, t / 2))]
    levels = int(rng.integers(2, 4)) if tall else 1
    gap = (h - base - t) / levels
    two = w > 0.85
    door_colour = np.clip(colour * 0.9, 0, 1)
    if two:
        doors = [_door(fr, -w / 2, -1.0, w / 2 - 0.01, 0.01, h - 0.02, d, door_colour),
                 _door(fr, w / 2, 1.0, w / 2 - 0.01, 0.01, h - 0.02, d, door_colour)]
    else:
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        doors = [_door(fr, side * w / 2, side, w - 0.02, 0.01, h - 0.02, d, door_colour)]
    surf = []
    for k in range(levels):
        z = base + k * gap
        if k > 0:
            boxes.append(fr.box((0, d / 2, z - t / 2), (w / 2 - t, d / 2 - t, t / 2)))
        s = _surface(fr, -w / 2 + t, t, w / 2 - t, d - 0.03, z, gap - t - 0.02, room, 0.03)
        s.inside = k % len(doors)
        surf.append(s)
    if not tall:
        surf.append(_surface(fr, -w / 2, 0, w / 2, d, h, 0.6, room))
    swing = w / 2 if two else w
    return Piece(boxes, surf, doors, fr.rect(-w / 2, 0, w / 2, d + swing), colour)


def kitchen_counter(rng, fr, room):
    """A kitchen counter (hard level): bays of a drawer above a hinged door along its front."""
    w, d, h = rng.uniform(1.2, 2.6), rng.uniform(0.55, 0.65), rng.uniform(0.86, 0.94)
    bays = int(np.clip(round(w / 0.6), 2, 4))
    bw = w / bays
    colour = _wood(rng)
    front = np.clip(colour * 1.15, 0, 1)
    boxes = [fr.box((0, d / 2, h / 2), (w / 2, d / 2, h / 2))]
    parts, dh, dd = [], 0.14, 0.8 * d
    for b in range(bays):
        x0 = -w / 2 + b * bw
        body = fr.point((x0 + bw / 2, d + 0.015 - dd / 2, h - 0.04 - dh / 2))
        parts.append(Openable(SLIDE, body, fr.yaw, np.zeros(3),
                              np.array([bw / 2 - 0.02, dd / 2, dh / 2 - 0.01]), 0.75 * dd,
                              np.append(front, 1.0), -1))
        side = 1.0 if b % 2 == 0 else -1.0
        x_h = x0 + bw if side > 0 else x0
        parts.append(_door(fr, x_h, side, bw - 0.02, 0.06, h - 0.08 - dh - 0.06, d, front))
    surf = [_surface(fr, -w / 2, 0, w / 2, d, h, 0.6, room)]
    return Piece(boxes, surf, parts, fr.rect(-w / 2, 0, w / 2, d + max(bw, 0.75 * dd)), colour)


WALL_PIECES = (counter, shelf, bed, sofa, dresser, cabinet, desk)
WALL_PIECE_WEIGHTS = np.array([1.0, 1.2, 0.5, 0.5, 1.2, 1.2, 0.8])
HARD_PIECES = WALL_PIECES + (cupboard, kitchen_counter)
# Hard-level rooms come in RoomR's four kinds, each with pieces it tries first and its own mix
# of wall pieces after them (weights over HARD_PIECES): a kitchen has about ten openables.
ROOM_KINDS = ("kitchen", "living_room", "bedroom", "bathroom")
ROOM_KIND_PIECES = {
    "kitchen": np.array([0.5, 0.5, 0.0, 0.0, 0.3, 0.8, 0.0, 2.0, 3.0]),
    "living_room": np.array([0.3, 1.2, 0.0, 1.0, 0.8, 0.8, 0.5, 1.0, 0.0]),
    "bedroom": np.array([0.0, 0.6, 1.0, 0.0, 1.5, 0.6, 0.6, 1.2, 0.0]),
    "bathroom": np.array([0.6, 0.5, 0.0, 0.0, 0.5, 1.2, 0.0, 1.5, 1.0]),
}
ROOM_KIND_REQUIRED = {
    "kitchen": (kitchen_counter, cupboard), "living_room": (cupboard, dresser),
    "bedroom": (dresser, cupboard), "bathroom": (kitchen_counter, cupboard),
}
