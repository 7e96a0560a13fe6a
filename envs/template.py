"""One MJCF template per family, with fixed slots, and the per-episode fields that fill them.

Slots, in geom order: the floor, walls, furniture boxes, static clutter parts (hard-level
templates only, `envs.levels`), drawer boxes (slide joints), door panels (hinge joints), then
per object a collision box followed by its visual parts (two
boxes, a sphere, a capsule). An episode fills the slots through batched model fields
(`geom_size`, `geom_pos`, `geom_quat`, `geom_rgba`, `geom_rbound`, `body_pos`, `body_quat`)
and `qpos`; unused slots are parked far outside the rooms, invisible (alpha 0) and held
still, so one compiled program serves every episode of the family.

Collision bits: static geoms (contype 1, conaffinity 2) meet objects only; drawers and doors
(1, 2) likewise; object collision boxes (2, 3) meet static geoms, openables and each other;
visual parts (0, 0) meet nothing. Objects collide through their oriented bounding box, the
same box the RoomR metrics use.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from envs import objects as ob
from envs.scene import CAPACITY, Capacity

PARK_Z = -30.0
OBJ_PARK = np.array([500.0, 500.0, 1.0])
TIMESTEP = 0.005


@dataclasses.dataclass(frozen=True)
class Layout:
    """Geom / body / qpos index ranges of a template (all static numpy)."""

    cap: Capacity
    floor: int
    walls: np.ndarray
    boxes: np.ndarray
    slides: np.ndarray  # geom ids
    hinges: np.ndarray
    obj_collision: np.ndarray  # (N,) geom ids
    obj_parts: np.ndarray  # (N, 4) geom ids
    clutter_parts: np.ndarray  # (C, 4) geom ids of the static clutter items (C = 0: none)
    slide_bodies: np.ndarray
    hinge_bodies: np.ndarray
    obj_bodies: np.ndarray
    slide_qpos: np.ndarray
    hinge_qpos: np.ndarray
    obj_qpos: np.ndarray  # (N,) start address of each freejoint (7 entries)
    ngeom: int
    nbody: int
    nq: int

    @property
    def openable_geoms(self) -> np.ndarray:
        return np.concatenate([self.slides, self.hinges])

    @property
    def openable_bodies(self) -> np.ndarray:
        return np.concatenate([self.slide_bodies, self.hinge_bodies])

    @property
    def openable_qpos(self) -> np.ndarray:
        return np.concatenate([self.slide_qpos, self.hinge_qpos])

    @property
    def num_openables(self) -> int:
        return len(self.slides) + len(self.hinges)


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.ravel(v))


class _Writer:
    """Writes geoms and bodies, either parked (the template) or with one scene's fields."""

    def __init__(self, fields: dict | None):
        self.f = fields
        self.geom = 0
        self.body = 1

    def geom_xml(self, name, gtype, contype, conaff, extra=""):
        g = self.geom
        self.geom += 1
        if self.f is None:
            size = {"box": "0.01 0.01 0.01", "sphere": "0.01", "capsule": "0.01 0.01"}[gtype]
            pose = f'pos="0 0 {PARK_Z}" rgba="0 0 0 0"'
        else:
            n = {"box": 3, "sphere": 1, "capsule": 2}[gtype]
            size = _fmt(np.maximum(self.f["geom_size"][g][:n], 1e-3))
            pose = (f'pos="{_fmt(self.f["geom_pos"][g])}" quat="{_fmt(self.f["geom_quat"][g])}" '
                    f'rgba="{_fmt(self.f["geom_rgba"][g])}"')
        return (f'<geom name="{name}" type="{gtype}" size="{size}" {pose} contype="{contype}" '
                f'conaffinity="{conaff}" {extra}/>')

    def body_open(self, name, default_pos):
        b = self.body
        self.body += 1
        if self.f is None:
            return f'<body name="{name}" pos="{_fmt(default_pos)}">'
        return (f'<body name="{name}" pos="{_fmt(self.f["body_pos"][b])}" '
                f'quat="{_fmt(self.f["body_quat"][b])}">')


def template_xml(family: str, fields: dict | None = None, keyframes: dict | None = None) -> str:
    """The MJCF of a family ('roomr' or 'mrmir').

    Args:
      family: the template family.
      fields: None for the template itself (every slot parked); or one scene's `SceneFields`
        as a dict, which writes a standalone scene with the same geom and body order.
      keyframes: optional {name: qpos} written as `<key>` elements.
    """
    cap = CAPACITY[family]
    w = _Writer(fields)
    body = [w.geom_xml("floor", "box", 1, 2)]
    body += [w.geom_xml(f"wall{i}", "box", 1, 2) for i in range(cap.walls)]
    body += [w.geom_xml(f"box{i}", "box", 1, 2) for i in range(cap.boxes)]
    body += [w.geom_xml(f"clutter{i}_{s}", ("box" if k < 2 else s), 1, 2)
             for i in range(cap.clutter) for k, s in enumerate(ob.PART_SLOTS)]
    for i in range(cap.slides):
        body.append(f'{w.body_open(f"slide{i}", (-100 - 3 * i, -100, PARK_Z))}'
                    f'<joint name="slide{i}" type="slide" axis="0 1 0" damping="50" armature="0.1"/>'
                    f'{w.geom_xml(f"slide{i}", "box", 1, 2)}</body>')
    for i in range(cap.hinges):
        body.append(f'{w.body_open(f"hinge{i}", (-100 - 3 * i, -110, PARK_Z))}'
                    f'<joint name="hinge{i}" type="hinge" axis="0 0 1" damping="50" armature="0.1"/>'
                    f'{w.geom_xml(f"hinge{i}", "box", 1, 2)}</body>')
    col_extra = 'mass="0.5" friction="1 0.01 0.001"'
    for i in range(cap.objects):
        head = w.body_open(f"obj{i}", OBJ_PARK + np.array([3.0 * i, 0, 0]))
        col = w.geom_xml(f"obj{i}_col", "box", 2, 3, col_extra)
        parts = "".join(w.geom_xml(f"obj{i}_{s}", ("box" if k < 2 else s), 0, 0, 'density="0"')
                        for k, s in enumerate(ob.PART_SLOTS))
        body.append(f'{head}<joint name="obj{i}" type="free" armature="0.001"/>{col}{parts}'
                    '</body>')
    keys = ""
    if keyframes:
        keys = "<keyframe>" + "".join(f'<key name="{k}" qpos="{_fmt(q)}"/>'
                                      for k, q in keyframes.items()) + "</keyframe>"
    nl = chr(10)
    return f"""<mujoco model="cavr_{family}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal"/>
  <size memory="64M"/>
  <custom>
    <numeric name="max_geom_pairs" data="{4 * cap.objects}"/>
    <numeric name="max_contact_points" data="{8 * cap.objects}"/>
  </custom>
  <asset><material name="mat"/></asset>  <!-- mjx.ray needs a material to exist -->
  <default><geom density="300" solref="0.01 1" friction="0.9 0.01 0.001"/></default>
  <worldbody>
    {nl.join(body)}
  </worldbody>
  {keys}
</mujoco>
"""


@functools.lru_cache(maxsize=None)
def template_model(family: str) -> tuple[mujoco.MjModel, Layout]:
    """The compiled template (cached) and its slot layout."""
    m = mujoco.MjModel.from_xml_string(template_xml(family))
    cap = CAPACITY[family]

    def gid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)

    def bid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)

    def qadr(n):
        return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)])

    layout = Layout(
        cap=cap, floor=gid("floor"),
        walls=np.array([gid(f"wall{i}") for i in range(cap.walls)]),
        boxes=np.array([gid(f"box{i}") for i in range(cap.boxes)]),
        slides=np.array([gid(f"slide{i}") for i in range(cap.slides)]),
        hinges=np.array([gid(f"hinge{i}") for i in range(cap.hinges)]),
        obj_collision=np.array([gid(f"obj{i}_col") for i in range(cap.objects)]),
        obj_parts=np.array([[gid(f"obj{i}_{s}") for s in ob.PART_SLOTS]
                            for i in range(cap.objects)]),
        clutter_parts=np.array([[gid(f"clutter{i}_{s}") for s in ob.PART_SLOTS]
                                for i in range(cap.clutter)], int).reshape(-1, ob.NUM_PARTS),
        slide_bodies=np.array([bid(f"slide{i}") for i in range(cap.slides)]),
        hinge_bodies=np.array([bid(f"hinge{i}") for i in range(cap.hinges)]),
        obj_bodies=np.array([bid(f"obj{i}") for i in range(cap.objects)]),
        slide_qpos=np.array([qadr(f"slide{i}") for i in range(cap.slides)]),
        hinge_qpos=np.array([qadr(f"hinge{i}") for i in range(cap.hinges)]),
        obj_qpos=np.array([qadr(f"obj{i}") for i in range(cap.objects)]),
        ngeom=m.ngeom, nbody=m.nbody, nq=m.nq,
    )
    return m, layout


def yaw_quat(yaw) -> np.ndarray:
    """(w, x, y, z) for a rotation by `yaw` about +z (works elementwise on arrays)."""
    yaw = np.asarray(yaw, float)
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def geom_aabb(gtype: np.ndarray, size: np.ndarray) -> np.ndarray:
    """MuJoCo's local bounding box (centre 0, half-extents) per geom: (G, 6)."""
    r, h = size[..., 0:1], size[..., 1:2]
    t = gtype[..., None]
    half = np.where(t == mujoco.mjtGeom.mjGEOM_BOX, size,
                    np.where(t == mujoco.mjtGeom.mjGEOM_SPHERE, np.repeat(r, 3, -1),
                             np.concatenate([r, r, r + h], -1)))
    return np.concatenate([np.zeros_like(half), half], -1)


def geom_rbound(gtype: np.ndarray, size: np.ndarray) -> np.ndarray:
    """MuJoCo's bounding-sphere radius per geom."""
    box = np.linalg.norm(size, axis=-1)
    sphere = size[..., 0]
    capsule = size[..., 0] + size[..., 1]
    t = gtype
    return np.where(t == mujoco.mjtGeom.mjGEOM_BOX, box,
                    np.where(t == mujoco.mjtGeom.mjGEOM_SPHERE, sphere,
                             np.where(t == mujoco.mjtGeom.mjGEOM_CAPSULE, capsule, box)))
