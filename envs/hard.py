"""The hard level's draws (`envs.levels`): room kinds, look-alike sets in the household
palette, non-moving clutter on furniture, and the goal openness of cupboards with something
inside.

Host numpy, deterministic for a given `np.random.Generator`; `envs.scene.generate_scene`
calls these for a `*_hard` template family and nothing else does.
"""

from __future__ import annotations

import numpy as np

from envs import furniture as fu
from envs import levels as lv
from envs import objects as ob
from envs.placement import place_on_surfaces

# Clutter is "books, boxes, decor": the families a shelf or a counter holds and nobody moves.
CLUTTER_FAMILIES = tuple(ob.FAMILY_NAMES.index(n) for n in (
    "book", "book", "book", "cardboard_box", "cardboard_box", "vase", "candle", "statue",
    "bowl", "plate", "towel", "bottle", "mug", "can"))
LOOKALIKE_SET_P = {"roomr": 0.25, "mrmir": 0.35}  # chance that the next draw starts a set
LOOKALIKE_SET_SIZE = {"roomr": (2, 4), "mrmir": (3, 5)}  # [lo, hi) instances per set
CLUTTER_PER_ROOM = (18.0, 12, 28)  # Poisson mean, clipped to [lo, hi]
CLUTTER_COPIES_P = 0.25  # chance a clutter item copies a pickupable's family and material
INSIDE_WEIGHT = 3.0  # placement weight of a cupboard shelf per m^2 (furniture tops: 1)
FLOOR_WEIGHT = 0.03  # of the floor per m^2 (the standard level's 0.08 put a third there)
OPEN_WIDE = (0.75, 1.0)  # goal openness of a door with a pickupable behind it


def room_kinds(rng: np.random.Generator, num_rooms: int) -> tuple:
    """A kind per room (`furniture.ROOM_KINDS`); an apartment's first room is a kitchen."""
    kinds = [fu.ROOM_KINDS[int(rng.integers(len(fu.ROOM_KINDS)))] for _ in range(num_rooms)]
    if num_rooms > 1:
        kinds[0] = "kitchen"
    return tuple(kinds)


def draw_objects(rng: np.random.Generator, n: int, family: str):
    """`n` pickupables as (instances, palette indices, looks): singles of distinct families, and
    look-alike sets (instances of one family and one material, differing only in size and
    detail). `family` is the task family ('roomr' or 'mrmir')."""
    perm = list(rng.permutation(ob.NUM_FAMILIES))
    lo, hi = LOOKALIKE_SET_SIZE[family]
    out, mats, looks = [], [], []
    while len(out) < n:
        fam = perm.pop() if perm else int(rng.integers(ob.NUM_FAMILIES))
        mat = lv.draw_material(rng)
        look = lv.material_look(rng, mat)
        k = int(rng.integers(lo, hi)) if rng.uniform() < LOOKALIKE_SET_P[family] else 1
        for _ in range(min(k, n - len(out))):
            out.append(ob.sample_instance(rng, int(fam), look=look))
            mats.append(mat)
            looks.append(look)
    return out, np.array(mats, int), looks


def surface_weights(surfaces) -> np.ndarray:
    """Placement weights of pickupables: area, the floor at `FLOOR_WEIGHT`, cupboard shelves
    at `INSIDE_WEIGHT`."""
    w = np.array([max(s.area, 0) * (FLOOR_WEIGHT if s.piece == -2 else INSIDE_WEIGHT if s.inside >= 0 else 1.0)
                  for s in surfaces])
    return w / w.sum()


def place_clutter(rng, surfaces, aabbs, objects, obj_material, obj_looks, num_rooms, capacity):
    """Static clutter on furniture surfaces, room by room, clear of `aabbs` (appended to).

    Returns (instances, positions (C, 3), yaws (C,), palette indices (C,)). A quarter of the
    items copy a pickupable's family and material (a look-alike that never moves)."""
    items, pos, yaw, mats = [], [], [], []
    mean, lo, hi = CLUTTER_PER_ROOM
    for room in range(num_rooms):
        idx = [k for k, s in enumerate(surfaces) if s.room == room and s.piece >= 0]
        if not idx:
            continue
        area = np.array([max(surfaces[k].area, 1e-4) for k in idx])
        want = int(np.clip(rng.poisson(mean), lo, hi))
        for _ in range(want):
            if len(items) >= capacity:
                break
            if objects and rng.uniform() < CLUTTER_COPIES_P:
                j = int(rng.integers(len(objects)))
                fam, mat, look = objects[j].family, int(obj_material[j]), obj_looks[j]
            else:
                fam = CLUTTER_FAMILIES[int(rng.integers(len(CLUTTER_FAMILIES)))]
                mat = lv.draw_material(rng)
                look = lv.material_look(rng, mat)
            inst = ob.sample_instance(rng, int(fam), look=look)
            got = place_on_surfaces(rng, inst, surfaces, idx, area / area.sum(), aabbs, 10)
            if got is not None:
                items.append(inst)
                pos.append(got[1])
                yaw.append(got[2])
                mats.append(mat)
    return (items, np.array(pos).reshape(-1, 3), np.array(yaw, float),
            np.array(mats, int))


def doors_of_surfaces(pieces, surfaces) -> np.ndarray:
    """(S,) the scene openable index of the door in front of each surface, -1 for none."""
    offsets = np.cumsum([0] + [len(p.openables) for p in pieces])
    return np.array([offsets[s.piece] + s.inside if s.inside >= 0 else -1 for s in surfaces])


def open_wide_behind(rng, openness, surfaces, obj_surface, door_of_surface) -> np.ndarray:
    """Goal openness with every door that has a pickupable behind it open wide (so every
    such object can be seen and reached in the goal state; the task check still applies)."""
    out = np.array(openness, float)
    for k in set(int(door_of_surface[s]) for s in obj_surface if door_of_surface[s] >= 0):
        out[k] = rng.uniform(*OPEN_WIDE)
    return out
