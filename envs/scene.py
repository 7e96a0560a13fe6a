"""Scene generation: floor plan, furniture, openables and pickupable objects, from a seed.

Host-side numpy, deterministic for a given `np.random.Generator`. The scene's object poses here
are the *placed* goal configuration; physics settles it afterwards (`envs.settle`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import floorplan as fp
from envs import furniture as fu
from envs import navigation as nav
from envs import objects as ob


@dataclasses.dataclass(frozen=True)
class Capacity:
    """Static slot counts of a family's MJCF template."""

    walls: int
    boxes: int  # furniture boxes
    slides: int
    hinges: int
    objects: int
    min_objects: int
    max_objects: int


CAPACITY = {
    "roomr": Capacity(walls=8, boxes=40, slides=6, hinges=3, objects=24, min_objects=7,
                      max_objects=24),
    "mrmir": Capacity(walls=24, boxes=120, slides=12, hinges=8, objects=40, min_objects=7,
                      max_objects=40),
}


@dataclasses.dataclass
class Scene:
    family: str
    plan: fp.FloorPlan
    pieces: list
    boxes: np.ndarray  # (B, 2, 3) furniture boxes (centre, half)
    box_rgba: np.ndarray  # (B, 4)
    openables: list
    surfaces: list
    objects: list  # ObjectInstance
    obj_pos: np.ndarray  # (N, 3) placed positions (goal, before settling)
    obj_yaw: np.ndarray  # (N,)
    obj_surface: np.ndarray  # (N,) surface index
    openness: np.ndarray  # (O,) goal openness of each openable


def _aabb(centre, half):
    return np.concatenate([centre - half, centre + half])


def _overlap(a, b, tol=1e-3):
    return bool(np.all(a[:3] < b[3:] - tol) and np.all(b[:3] < a[3:] - tol))


def _rect_overlap(a, b):
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def yaw_half_extents(half: np.ndarray, yaw: float) -> np.ndarray:
    """World AABB half-extents of an upright box with local half-extents `half` at `yaw`."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return np.array([c * half[0] + s * half[1], s * half[0] + c * half[1], half[2]])


def _wall_slots(plan, room):
    """Candidate (origin, inward normal, length) wall segments of one room."""
    out = []
    for r in plan.rects[plan.rect_room == room]:
        x0, y0, x1, y1 = r
        out += [((x0, y0), (1, 0), (x0, y0, x0, y1)), ((x1, y0), (-1, 0), (x1, y0, x1, y1)),
                ((x0, y0), (0, 1), (x0, y0, x1, y0)), ((x0, y1), (0, -1), (x0, y1, x1, y1))]
    return out


def _place_furniture(rng, plan, cap):
    pieces, footprints = [], []
    n_boxes = n_slide = n_hinge = 0
    for room in range(plan.num_rooms):
        room_rects = plan.rects[plan.rect_room == room]
        room_area = float(np.sum((room_rects[:, 2] - room_rects[:, 0])
                                 * (room_rects[:, 3] - room_rects[:, 1])))
        wanted = int(np.clip(rng.poisson(1.5 + room_area / 7.0), 1, 7))
        slots = _wall_slots(plan, room)
        for _ in range(wanted * 6):
            if wanted <= 0:
                break
            free_standing = rng.uniform() < 0.2
            if free_standing:
                r = room_rects[rng.integers(len(room_rects))]
                centre = rng.uniform(r[:2] + 1.0, np.maximum(r[2:] - 1.0, r[:2] + 1.0))
                piece = fu.table(rng, centre, room, low=rng.uniform() < 0.4)
                margin = 0.6
            else:
                origin, normal, seg = slots[rng.integers(len(slots))]
                normal = np.array(normal, float)
                along = np.array([normal[1], -normal[0]])
                length = abs(seg[2] - seg[0]) + abs(seg[3] - seg[1])
                t = rng.uniform(0.6, max(length - 0.6, 0.61))
                start = np.array(seg[:2]) if along @ (np.array(seg[2:]) - seg[:2]) > 0 else \
                    np.array(seg[2:])
                wall_pt = start + along * t
                kind = rng.choice(len(fu.WALL_PIECES), p=fu.WALL_PIECE_WEIGHTS
                                  / fu.WALL_PIECE_WEIGHTS.sum())
                piece = fu.WALL_PIECES[kind](rng, fu.WallFrame(wall_pt, normal), room)
                margin = 0.45
            if not _piece_fits(plan, room, piece, footprints, margin):
                continue
            ns = sum(o.kind == fu.SLIDE for o in piece.openables)
            nh = len(piece.openables) - ns
            if (n_boxes + len(piece.boxes) > cap.boxes or n_slide + ns > cap.slides
                    or n_hinge + nh > cap.hinges):
                continue
            n_boxes += len(piece.boxes)
            n_slide += ns
            n_hinge += nh
            pieces.append(piece)
            footprints.append(piece.footprint)
            wanted -= 1
    return pieces


def _piece_fits(plan, room, piece, footprints, margin):
    fpr = piece.footprint
    grid = np.stack(np.meshgrid(np.linspace(fpr[0] + 0.01, fpr[2] - 0.01, 6),
                                np.linspace(fpr[1] + 0.01, fpr[3] - 0.01, 6), indexing="ij"), -1)
    rects = plan.rects[plan.rect_room == room]
    sub = fp.FloorPlan(rects, np.zeros(len(rects), int), plan.walls, plan.doors, 0.0)
    if not sub.contains(grid).all():
        return False
    grown = fpr + np.array([-margin, -margin, margin, margin])
    if any(_rect_overlap(grown, f) for f in footprints):
        return False
    return not any(_rect_overlap(fpr, d) for d in plan.doors)


def _place_objects(rng, family, surfaces, boxes, cap, plan):
    n = int(np.clip(round(7 + rng.gamma(2.0, 2.7)), cap.min_objects, cap.max_objects))
    if family == "mrmir":
        n = int(np.clip(round(n * (0.6 + 0.25 * plan.num_rooms)), cap.min_objects,
                        cap.max_objects))
    families = _draw_families(rng, n, family)
    placed, pos, yaw, surf_idx = [], [], [], []
    aabbs = [_aabb(c, h) for c, h in boxes]
    weights = np.array([max((s.rect[2] - s.rect[0]) * (s.rect[3] - s.rect[1]), 0) *
                        (0.08 if s.piece == -2 else 1.0) for s in surfaces])
    weights = weights / weights.sum()
    for fam in families:
        inst = ob.sample_instance(rng, int(fam))
        for _ in range(30):
            k = int(rng.choice(len(surfaces), p=weights))
            p, y = try_place(rng, inst, surfaces[k], aabbs)
            if p is not None:
                aabbs.append(_aabb(p, yaw_half_extents(inst.half_extents, y)))
                placed.append(inst)
                pos.append(p)
                yaw.append(y)
                surf_idx.append(k)
                break
    return placed, np.array(pos).reshape(-1, 3), np.array(yaw), np.array(surf_idx, int)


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
        box = _aabb(p, he)
        if not any(_overlap(box, a) for a in aabbs):
            return p, y
    return None, None


def _draw_families(rng, n, family):
    """Mostly distinct families; RoomR has a same-type twin for about 10% of moved objects,
    MrMIR deliberately holds several instances of one family."""
    perm = list(rng.permutation(ob.NUM_FAMILIES))
    out = []
    twin_p = 0.07 if family == "roomr" else 0.0
    while len(out) < n:
        if out and rng.uniform() < twin_p:
            out.append(out[int(rng.integers(len(out)))])
        else:
            out.append(perm.pop() if perm else int(rng.integers(ob.NUM_FAMILIES)))
    if family == "mrmir":  # a multi-instance family: 3-4 instances of one family
        fam = out[0]
        for k in range(1, min(int(rng.integers(3, 5)), n)):
            out[k] = fam
    return np.array(out)


def generate_scene(rng: np.random.Generator, family: str) -> Scene:
    """Draws one scene of `family` ('roomr' or 'mrmir')."""
    cap = CAPACITY[family]
    for _ in range(50):
        plan = fp.roomr_floorplan(rng) if family == "roomr" else fp.mrmir_floorplan(rng)
        if len(plan.walls) > cap.walls:
            continue
        pieces = _place_furniture(rng, plan, cap)
        surfaces = [s for p_i, p in enumerate(pieces) for s in p.surfaces]
        for p_i, p in enumerate(pieces):
            for s in p.surfaces:
                s.piece = p_i
        for r, room in zip(plan.rects, plan.rect_room):
            surfaces.append(fu.Surface(r + np.array([0.3, 0.3, -0.3, -0.3]), 0.0, 2.0,
                                       int(room), -2))
        boxes = np.array([b for p in pieces for b in p.boxes]).reshape(-1, 2, 3)
        floor_blocks = [_aabb(np.array([*((f[:2] + f[2:]) / 2), 0.5]),
                              np.array([*((f[2:] - f[:2]) / 2), 0.5])) for p in pieces
                        for f in [p.footprint]]
        obj_aabb_boxes = list(boxes) + [np.stack([(a[:3] + a[3:]) / 2, (a[3:] - a[:3]) / 2])
                                        for a in floor_blocks]
        obj_aabb_boxes += [np.stack([[ (d[0] + d[2]) / 2, (d[1] + d[3]) / 2, 0.5],
                                      [(d[2] - d[0]) / 2, (d[3] - d[1]) / 2, 0.5]])
                           for d in plan.doors]
        objects, pos, yaw, surf = _place_objects(rng, family, surfaces, obj_aabb_boxes, cap, plan)
        if len(objects) < cap.min_objects:
            continue
        openables = [o for p in pieces for o in p.openables]
        for p_i, p in enumerate(pieces):
            for o in p.openables:
                o.piece = p_i
        rgba = np.array([np.append(p.colour, 1.0) for p in pieces for _ in p.boxes]).reshape(-1, 4)
        openness = np.where(rng.uniform(size=len(openables)) < 0.6, 0.0,
                            rng.uniform(0.0, 1.0, len(openables)))
        if not openables and rng.uniform() < 0.95:
            continue  # RoomR: almost every scene has something to open
        scene = Scene(family, plan, pieces, boxes, rgba, openables, surfaces, objects, pos, yaw,
                      surf, openness)
        if _navigable(scene):
            return scene
    raise RuntimeError("could not generate a navigable scene in 50 tries")


def furniture_footprints(scene: Scene) -> np.ndarray:
    """(P, 4) footprints of furniture pieces (open parts not included)."""
    return np.array([[*(b[0][:2] - b[1][:2]), *(b[0][:2] + b[1][:2])] for b in scene.boxes
                     if b[0][2] - b[1][2] < nav.CAMERA_HEIGHT + 0.3]).reshape(-1, 4)


def _navigable(scene: Scene) -> bool:
    """Every room keeps some reachable floor, all in one connected component."""
    xs, ys, free = nav.free_lattice(scene.plan, furniture_footprints(scene))
    comp = nav.largest_component(free)
    if comp.sum() < 4:
        return False
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)
    for room in range(scene.plan.num_rooms):
        rects = scene.plan.rects[scene.plan.rect_room == room]
        sub = fp.FloorPlan(rects, np.zeros(len(rects), int), scene.plan.walls, scene.plan.doors,
                           0.0)
        if not (comp & sub.contains(grid)).any():
            return False
    return True
