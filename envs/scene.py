"""Scene generation: floor plan, furniture, openables and pickupable objects, from a seed.

Host-side numpy, deterministic for a given `np.random.Generator`. The scene's object poses here
are the *placed* goal configuration; physics settles it afterwards (`envs.settle`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import floorplan as fp
from envs import furniture as fu
from envs import hard as hd
from envs import levels as lv
from envs import navigation as nav
from envs import objects as ob
from envs.placement import aabb, place_on_surfaces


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
    clutter: int = 0  # non-moving clutter items (static, the object slot layout)


CAPACITY = {  # keyed by template family (`envs.levels`)
    "roomr": Capacity(walls=8, boxes=40, slides=6, hinges=3, objects=24, min_objects=7,
                      max_objects=24),
    "mrmir": Capacity(walls=24, boxes=120, slides=12, hinges=8, objects=40, min_objects=7,
                      max_objects=40),
    "roomr_hard": Capacity(walls=8, boxes=64, slides=12, hinges=10, objects=24, min_objects=7,
                           max_objects=24, clutter=32),
    "mrmir_hard": Capacity(walls=24, boxes=160, slides=20, hinges=16, objects=40,
                           min_objects=7, max_objects=40, clutter=64),
}


FLOOR_BLOCK_TOP = {"standard": 1.0, "hard": 0.06}  # see generate_scene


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
    # hard level (`envs.levels`); empty at the standard level
    obj_material: np.ndarray = None  # (N,) palette index
    clutter: list = dataclasses.field(default_factory=list)  # ObjectInstance, static
    clutter_pos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    clutter_yaw: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    clutter_material: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, int))
    room_kinds: tuple = ()  # per room, one of furniture.ROOM_KINDS


def _rect_overlap(a, b):
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _wall_slots(plan, room):
    """Candidate (origin, inward normal, length) wall segments of one room."""
    out = []
    for r in plan.rects[plan.rect_room == room]:
        x0, y0, x1, y1 = r
        out += [((x0, y0), (1, 0), (x0, y0, x0, y1)), ((x1, y0), (-1, 0), (x1, y0, x1, y1)),
                ((x0, y0), (0, 1), (x0, y0, x1, y0)), ((x0, y1), (0, -1), (x0, y1, x1, y1))]
    return out


def _place_furniture(rng, plan, cap, room_kinds=None):
    """Furniture pieces room by room. With `room_kinds` (the hard level) each room first tries
    its kind's required pieces (`furniture.ROOM_KIND_REQUIRED`, four tries each), then draws
    wall pieces from `furniture.HARD_PIECES` with its kind's weights, one more piece in all
    than a standard room."""
    pieces, footprints = [], []
    n_boxes = n_slide = n_hinge = 0
    for room in range(plan.num_rooms):
        room_rects = plan.rects[plan.rect_room == room]
        room_area = float(np.sum((room_rects[:, 2] - room_rects[:, 0])
                                 * (room_rects[:, 3] - room_rects[:, 1])))
        wanted = int(np.clip(rng.poisson(1.5 + room_area / 7.0), 1, 7))
        kinds, weights = fu.WALL_PIECES, fu.WALL_PIECE_WEIGHTS
        required, tries = [], 0
        if room_kinds is not None:
            kinds, weights = fu.HARD_PIECES, fu.ROOM_KIND_PIECES[room_kinds[room]]
            required = [fu.HARD_PIECES.index(f) for f in fu.ROOM_KIND_REQUIRED[room_kinds[room]]]
            wanted = max(wanted + 1, len(required))
        slots = _wall_slots(plan, room)
        for _ in range(wanted * 6 + 4 * len(required)):
            if wanted <= 0:
                break
            if required and tries == 4:  # this required piece does not fit: go on
                required, tries = required[1:], 0
            first = required[0] if required else None
            tries += first is not None
            free_standing = rng.uniform() < 0.2 and first is None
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
                kind = rng.choice(len(kinds), p=weights / weights.sum())
                kind = kind if first is None else first
                piece = kinds[kind](rng, fu.WallFrame(wall_pt, normal), room)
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
            if first is not None:
                required, tries = required[1:], 0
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


def _place_objects(rng, family, surfaces, boxes, cap, plan, hard=False):
    """Pickupables on surfaces; `family` is the task family. Returns (instances, positions,
    yaws, surface indices, palette indices, looks, the placement boxes so far); the hard
    level draws look-alike sets in the palette (`envs.hard`), the standard one random hues
    (palette index -1)."""
    n = int(np.clip(round(7 + rng.gamma(2.0, 2.7)), cap.min_objects, cap.max_objects))
    if family == "mrmir":
        n = int(np.clip(round(n * (0.6 + 0.25 * plan.num_rooms)), cap.min_objects,
                        cap.max_objects))
    if hard:
        drawn, mats, looks = hd.draw_objects(rng, n, family)
        weights = hd.surface_weights(surfaces)
    else:
        drawn = _draw_families(rng, n, family)
        mats, looks = np.full(n, -1), [None] * n
        weights = np.array([max(s.area, 0) * (0.08 if s.piece == -2 else 1.0)
                            for s in surfaces])
        weights = weights / weights.sum()
    placed, pos, yaw, surf_idx, kept = [], [], [], [], []
    aabbs = [aabb(c, h) for c, h in boxes]
    every = np.arange(len(surfaces))
    for j, fam in enumerate(drawn):
        inst = fam if hard else ob.sample_instance(rng, int(fam))
        got = place_on_surfaces(rng, inst, surfaces, every, weights, aabbs, 30)
        if got is not None:
            placed.append(inst)
            surf_idx.append(got[0])
            pos.append(got[1])
            yaw.append(got[2])
            kept.append(j)
    return (placed, np.array(pos).reshape(-1, 3), np.array(yaw), np.array(surf_idx, int),
            np.asarray(mats)[kept], [looks[j] for j in kept], aabbs)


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
    """Draws one scene of template family `family` ('roomr', 'mrmir', or their hard level
    'roomr_hard', 'mrmir_hard'; see `envs.levels`)."""
    cap = CAPACITY[family]
    task, hard = lv.task_family(family), lv.level_of(family) == "hard"
    for _ in range(50):
        plan = fp.roomr_floorplan(rng) if task == "roomr" else fp.mrmir_floorplan(rng)
        if len(plan.walls) > cap.walls:
            continue
        kinds = hd.room_kinds(rng, plan.num_rooms) if hard else None
        pieces = _place_furniture(rng, plan, cap, kinds)
        surfaces = [s for p_i, p in enumerate(pieces) for s in p.surfaces]
        for p_i, p in enumerate(pieces):
            for s in p.surfaces:
                s.piece = p_i
        for r, room in zip(plan.rects, plan.rect_room):
            surfaces.append(fu.Surface(r + np.array([0.3, 0.3, -0.3, -0.3]), 0.0, 2.0,
                                       int(room), -2))
        boxes = np.array([b for p in pieces for b in p.boxes]).reshape(-1, 2, 3)
        # Floor objects keep out of furniture footprints (and the space open parts sweep).
        # The standard level's blocks reach 1 m up, which also keeps objects off every
        # surface below 1 m (generator 2.0, kept so its tasks stay as measured); the hard
        # level's blocks reach 6 cm, under the lowest shelf.
        top = FLOOR_BLOCK_TOP["hard" if hard else "standard"]
        floor_blocks = [aabb(np.array([*((f[:2] + f[2:]) / 2), top / 2]),
                             np.array([*((f[2:] - f[:2]) / 2), top / 2])) for p in pieces
                        for f in [p.footprint]]
        obj_aabb_boxes = list(boxes) + [np.stack([(a[:3] + a[3:]) / 2, (a[3:] - a[:3]) / 2])
                                        for a in floor_blocks]
        obj_aabb_boxes += [np.stack([[ (d[0] + d[2]) / 2, (d[1] + d[3]) / 2, 0.5],
                                      [(d[2] - d[0]) / 2, (d[3] - d[1]) / 2, 0.5]])
                           for d in plan.doors]
        objects, pos, yaw, surf, mats, looks, aabbs = _place_objects(
            rng, task, surfaces, obj_aabb_boxes, cap, plan, hard)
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
        if hard:
            scene.room_kinds, scene.obj_material = kinds, mats
            door_of = hd.doors_of_surfaces(pieces, surfaces)
            scene.openness = hd.open_wide_behind(rng, openness, surfaces, surf, door_of)
            (scene.clutter, scene.clutter_pos, scene.clutter_yaw,
             scene.clutter_material) = hd.place_clutter(rng, surfaces, aabbs, objects, mats,
                                                        looks, plan.num_rooms, cap.clutter)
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
