"""Scene -> the per-episode arrays that fill a family template's slots (host numpy).

`SceneFields` holds everything a batched program needs about one scene: model fields for the
MJX model, procedural texture parameters for the renderer, and the ground truth the metrics
and the oracle use (object boxes, families, which slots are in use). None of it reaches the
agent.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import levels as lv
from envs import objects as ob
from envs.furniture import ROOM_KINDS
from envs.hard import doors_of_surfaces
from envs import template as tp
from envs.scene import Scene

WALL_RGBA = np.array([0.85, 0.83, 0.78, 1.0])


@dataclasses.dataclass
class SceneFields:
    geom_size: np.ndarray  # (G, 3)
    geom_pos: np.ndarray  # (G, 3)
    geom_quat: np.ndarray  # (G, 4)
    geom_rgba: np.ndarray  # (G, 4)
    geom_rbound: np.ndarray  # (G,)
    geom_texture: np.ndarray  # (G, 4)
    body_pos: np.ndarray  # (B, 3)
    body_quat: np.ndarray  # (B, 4)
    body_mass: np.ndarray  # (B,)
    body_inertia: np.ndarray  # (B, 3) principal moments
    qpos: np.ndarray  # (nq,) placed goal configuration
    obj_valid: np.ndarray  # (N,) bool
    obj_half: np.ndarray  # (N, 3) oriented bounding box half-extents
    obj_family: np.ndarray  # (N,) int, -1 unused
    open_valid: np.ndarray  # (O,) bool, slides then hinges
    open_qmax: np.ndarray  # (O,) joint value at openness 1
    open_piece: np.ndarray  # (O,) furniture piece index, -1 unused
    area: float
    hard: dict = dataclasses.field(default_factory=dict)  # `hard_fields`; empty if standard

    def as_dict(self) -> dict:
        out = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)
               if f.name != "hard"}
        return {**out, **{k: np.asarray(v) for k, v in self.hard.items()}}


def _tex(rng, kind=None):
    kind = rng.choice([0, 1, 2]) if kind is None else kind
    return np.array([kind, rng.uniform(1.5, 6.0), rng.uniform(0.1, 0.35), rng.uniform()])


def scene_fields(scene: Scene, rng: np.random.Generator) -> SceneFields:
    """Fills the template of `scene.family` with `scene` (objects at their placed poses)."""
    m, lay = tp.template_model(scene.family)
    cap = lay.cap
    size = m.geom_size.copy()
    pos = m.geom_pos.copy()
    quat = m.geom_quat.copy()
    rgba = m.geom_rgba.copy()
    tex = np.zeros((m.ngeom, 4))
    body_pos = m.body_pos.copy()
    body_quat = m.body_quat.copy()
    qpos = m.qpos0.copy()

    b = scene.plan.bounds()
    pos[lay.floor] = [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, -0.05]
    size[lay.floor] = [(b[2] - b[0]) / 2 + 0.5, (b[3] - b[1]) / 2 + 0.5, 0.05]
    rgba[lay.floor] = np.append(np.clip(rng.uniform(0.3, 0.7, 3), 0, 1), 1)
    tex[lay.floor] = _tex(rng, kind=rng.choice([1, 2]))
    wall_rgba = np.append(np.clip(WALL_RGBA[:3] * rng.uniform(0.85, 1.1, 3), 0, 1), 1)
    for k, (c, h) in enumerate(scene.plan.walls):
        g = lay.walls[k]
        pos[g], size[g], rgba[g] = c, h, wall_rgba
        tex[g] = [0, 1.0, 0.0, 0.0]
    for k, ((c, h), col) in enumerate(zip(scene.boxes, scene.box_rgba)):
        g = lay.boxes[k]
        pos[g], size[g], rgba[g] = c, h, col
        tex[g] = _tex(rng)

    open_valid = np.zeros(lay.num_openables, bool)
    open_qmax = np.zeros(lay.num_openables)
    open_piece = np.full(lay.num_openables, -1)
    slides = [i for i, o in enumerate(scene.openables) if o.kind == 0]
    hinges = [i for i, o in enumerate(scene.openables) if o.kind == 1]
    open_order = []
    for group, offset in ((slides, 0), (hinges, cap.slides)):
        for k, i_scene in enumerate(group):
            o = scene.openables[i_scene]
            slot = offset + k
            g, bd = lay.openable_geoms[slot], lay.openable_bodies[slot]
            body_pos[bd] = o.body_pos
            body_quat[bd] = tp.yaw_quat(o.yaw)
            pos[g], size[g], rgba[g] = o.geom_pos, o.geom_half, o.rgba
            quat[g] = [1, 0, 0, 0]
            tex[g] = _tex(rng, kind=0)
            open_valid[slot] = True
            open_qmax[slot] = o.qmax
            open_piece[slot] = o.piece
            open_order.append((i_scene, slot))
    for i_scene, slot in open_order:
        qpos[lay.openable_qpos[slot]] = scene.openness[i_scene] * open_qmax[slot]

    obj_valid = np.zeros(cap.objects, bool)
    obj_half = np.full((cap.objects, 3), 0.01)
    obj_family = np.full(cap.objects, -1)
    for i, inst in enumerate(scene.objects):
        gc = lay.obj_collision[i]
        size[gc] = inst.half_extents
        pos[gc] = 0.0
        quat[gc] = [1, 0, 0, 0]
        for k in range(ob.NUM_PARTS):
            g = lay.obj_parts[i, k]
            size[g], pos[g], quat[g] = inst.size[k], inst.pos[k], inst.quat[k]
            rgba[g] = inst.rgba[k]
            tex[g] = inst.texture[k]
        a = lay.obj_qpos[i]
        qpos[a:a + 3] = scene.obj_pos[i]
        qpos[a + 3:a + 7] = tp.yaw_quat(scene.obj_yaw[i])
        obj_valid[i] = True
        obj_half[i] = inst.half_extents
        obj_family[i] = inst.family
    hard = {}
    if lay.cap.clutter:
        _household_surfaces(scene, lay, rng, rgba, tex, open_piece)
        for c, inst in enumerate(scene.clutter):
            turn = tp.yaw_quat(scene.clutter_yaw[c])
            rot = ob.quat_to_mat(turn)
            for k in np.flatnonzero(inst.active):
                g = lay.clutter_parts[c, k]
                size[g], rgba[g], tex[g] = inst.size[k], inst.rgba[k], inst.texture[k]
                pos[g] = scene.clutter_pos[c] + rot @ inst.pos[k]
                quat[g] = tp.quat_mul(turn, inst.quat[k])
        hard = hard_fields(scene, lay, open_order)
    rbound = tp.geom_rbound(m.geom_type, size)
    body_mass, body_inertia = _inertia(m, lay, size)
    return SceneFields(size, pos, quat, rgba, rbound, tex, body_pos, body_quat, body_mass,
                       body_inertia, qpos, obj_valid,
                       obj_half, obj_family, open_valid, open_qmax, open_piece, scene.plan.area,
                       hard)


FLOOR_MATERIALS = ("oak", "walnut", "pine", "grey", "beige", "taupe", "light_grey")
WALL_MATERIALS = ("white", "cream", "light_grey", "beige")
FURNITURE_MATERIALS = ("oak", "walnut", "pine", "white", "cream", "grey", "charcoal", "black")


def _household_surfaces(scene, lay, rng, rgba, tex, open_piece) -> None:
    """The hard level's floor, walls and furniture in the household palette (in place):
    one material for the floor, one for the walls, one per furniture piece (its boxes and
    its doors and drawers)."""
    names = [m[0] for m in lv.PALETTE]

    def look(choices):
        return lv.material_look(rng, names.index(choices[int(rng.integers(len(choices)))]))

    c, t = look(FLOOR_MATERIALS)
    rgba[lay.floor, :3], tex[lay.floor] = c, t
    c, t = look(WALL_MATERIALS)
    rgba[lay.walls[:len(scene.plan.walls)], :3], tex[lay.walls[:len(scene.plan.walls)]] = c, t
    piece_looks = [look(FURNITURE_MATERIALS) for _ in scene.pieces]
    k = 0
    for p_i, piece in enumerate(scene.pieces):
        for _ in piece.boxes:
            rgba[lay.boxes[k], :3], tex[lay.boxes[k]] = piece_looks[p_i]
            k += 1
    for slot in np.flatnonzero(open_piece >= 0):
        c, t = piece_looks[open_piece[slot]]
        g = lay.openable_geoms[slot]
        rgba[g, :3], tex[g] = np.clip(c * 0.9, 0, 1), t


MAX_ROOMS = 8
HARD_SCENE_KEYS = ("obj_material", "clutter_valid", "clutter_family", "clutter_material",
                   "clutter_pos", "room_kind", "inside_box", "inside_open")


def hard_fields(scene: Scene, lay, open_order) -> dict:
    """The hard level's ground truth for the statistics (`envs.stats`): palette indices of
    pickupables and clutter, clutter families and positions, room kinds, and the cupboard
    shelves (`inside_box`: (K, 6) lo, hi of the space above a shelf; `inside_open`: the
    openable slot of the door in front of it, -1 unused)."""
    cap = lay.cap
    k_max = 3 * cap.hinges  # a cupboard has at most 3 shelves, each behind one of its doors
    n_c = len(scene.clutter)
    out = {"obj_material": np.full(cap.objects, -1), "clutter_valid": np.zeros(cap.clutter, bool),
           "clutter_family": np.full(cap.clutter, -1),
           "clutter_material": np.full(cap.clutter, -1),
           "clutter_pos": np.zeros((cap.clutter, 3)),
           "room_kind": np.full(MAX_ROOMS, -1),
           "inside_box": np.zeros((k_max, 6)),
           "inside_open": np.full(k_max, -1)}
    out["obj_material"][:len(scene.objects)] = scene.obj_material
    out["clutter_valid"][:n_c] = True
    out["clutter_family"][:n_c] = [c.family for c in scene.clutter]
    out["clutter_material"][:n_c] = scene.clutter_material
    out["clutter_pos"][:n_c] = scene.clutter_pos
    out["room_kind"][:len(scene.room_kinds)] = [ROOM_KINDS.index(k) for k in scene.room_kinds]
    slot_of = dict(open_order)  # scene openable index -> template slot
    door_of = doors_of_surfaces(scene.pieces, scene.surfaces)
    k = 0
    for s, door in zip(scene.surfaces, door_of):
        if door < 0:
            continue
        out["inside_box"][k] = [*s.rect[:2], s.z, *s.rect[2:], s.z + s.clearance]
        out["inside_open"][k] = slot_of[int(door)]
        k += 1
    return out


def _inertia(m, lay, size):
    """Masses and principal inertias of the movable bodies from their (box) collision geoms."""
    mass = m.body_mass.copy()
    inertia = m.body_inertia.copy()
    for bodies, geoms in ((lay.obj_bodies, lay.obj_collision),
                          (lay.openable_bodies, lay.openable_geoms)):
        for b, g in zip(bodies, geoms):
            h = size[g]
            mb = 0.5 if b in lay.obj_bodies else float(np.clip(300 * np.prod(2 * h), 0.2, 20))
            mass[b] = mb
            inertia[b] = mb / 3.0 * np.array([h[1] ** 2 + h[2] ** 2, h[0] ** 2 + h[2] ** 2,
                                              h[0] ** 2 + h[1] ** 2])
    return mass, inertia
