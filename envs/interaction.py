"""RoomR 2023's interaction rules, as predicates shared by the step and the task generator.

One definition of "can pick up here", "the goal is visible for the snap" and "can open or
close here": `envs.env.step` applies them to the agent's pose, and `envs.tasks` asks them of
every reachable lattice pose to keep only tasks some agent can undo (docs/CONVENTIONS.md
states each rule and the RoomR source it follows).

- **Seen** (AI2-THOR's visibility): a target point is *in frame* (inside the camera's field
  of view at the current heading and pitch) and *in sight* (the ray from the camera towards it
  first meets the target's own slot, or nothing before the target). The step also counts an
  object as seen when some pixel of its current frame shows it.
- **Reach**: AI2-THOR's `visibilityDistance`, 1.5 m horizontally from the agent's vertical
  axis; for an object or an openable to the nearest side of its box (centre distance minus the
  box's largest half extent), for the snap's goal to the goal centre.
- **PICKUP** takes the seen, reachable object nearest the pointed point (within 0.3 m of its
  box). **OPEN_CLOSE** the same for openables. **DROP** snaps the held object to its goal
  pose when the goal is seen (the held object is out of the room: nothing of it blocks the
  ray) and reachable and the point is within 0.5 m of the goal centre; otherwise the object
  leaves the hand where it is held (`hand_position`) and falls (`fall_rest`); the episode's
  physics settle then moves it, and anything it lands on, as MuJoCo's dynamics say.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs import template as tp
from envs import truth
from envs.camera import camera_rotation
from envs.navigation import CAMERA_HEIGHT
from envs.render import raycast

RULES = "roomr-2023"  # the rule set datasets are made for (their manifest's "rules")
REACH = 1.5  # m, AI2-THOR's visibilityDistance, horizontal from the agent's vertical axis
POINT_RADIUS = 0.3  # m, pointed point to an object's or openable's box
SNAP_RADIUS = 0.5  # m, pointed point to the goal centre for RoomR's snap
GOAL_SLACK = 0.05  # m, a goal ray may stop this much before the held object's box
TOP = 0.8  # the second target point of an object: 0.8 of the way from its centre to its top
# Where a held object is: AI2-THOR's default hand, in the camera's frame (RoomR's
# `hand_in_initial_position`: local position (0, -0.16, 0.38)), so it follows the pitch.
HAND_FORWARD = 0.38  # m, along the optical axis
HAND_BELOW = 0.16  # m, along the camera's down axis
HAND_CLEARANCE = 0.02  # m, kept between the held object and whatever is ahead of the hand
DROP_GAP = 0.002  # m, a fallen object's rest above the surface it lands on
GRAVITY = 9.81  # m/s^2
# AI2-THOR's Break.cs: a breakable object breaks when a collision's impulse exceeds this
BREAK_IMPULSE = 3.6  # N s
# AI2-THOR's breakable object types among the generator's shape families
BREAKABLE_FAMILIES = ("mug", "bottle", "bowl", "plate", "vase", "laptop", "phone", "statue")


@functools.lru_cache(maxsize=None)
def slot_maps(family: str):
    """(layout, geom -> object slot (G,), geom -> openable slot (G,)); -1 for other geoms."""
    m, lay = tp.template_model(family)
    geom_obj = np.full(m.ngeom, -1)
    for i, parts in enumerate(lay.obj_parts):
        geom_obj[parts] = i
    geom_open = np.full(m.ngeom, -1)
    geom_open[lay.openable_geoms] = np.arange(lay.num_openables)
    return lay, geom_obj, geom_open


def park_positions(family: str) -> np.ndarray:
    """(N, 3) float32 where each object slot waits out of the room (unused, or in the hand)."""
    n = slot_maps(family)[0].cap.objects
    return (tp.OBJ_PARK + np.arange(n)[:, None] * np.array([3.0, 0, 0])).astype(np.float32)


def tracked_map(family: str) -> np.ndarray:
    """(G,) the tracked slot each geom belongs to: objects 0..N-1, openables N..N+O-1."""
    lay, geom_obj, geom_open = slot_maps(family)
    return np.where(geom_obj >= 0, geom_obj,
                    np.where(geom_open >= 0, geom_open + lay.cap.objects, -1))


def camera_at(xy) -> jax.Array:
    """(3,) the camera position of an agent at `xy`."""
    return jnp.array([xy[0], xy[1], CAMERA_HEIGHT], jnp.float32)


def in_frame(pose, targets, fovy_deg: float) -> jax.Array:
    """(K,) whether each target point lies inside the square field of view at `pose`."""
    cam = pose[:3]
    # camera axes: right, up, backward
    local = jnp.matmul(targets - cam, camera_rotation(pose), precision="highest")
    half = jnp.tan(jnp.deg2rad(fovy_deg) / 2)
    ahead = -local[:, 2]
    return (ahead > 0) & (jnp.abs(local[:, 0]) <= half * ahead) & (
        jnp.abs(local[:, 1]) <= half * ahead)


def in_sight(xpos, xmat, table, cam, targets, owner, slack, family: str, chunk=None):
    """(K,) whether the ray from `cam` towards target k first meets tracked slot `owner[k]`
    (`tracked_map`), or nothing before `slack[k]` short of the target. One `raycast`."""
    v = targets - cam
    dist = jnp.linalg.norm(v, axis=-1)
    t, gid = raycast(xpos, xmat, table, cam, v / jnp.maximum(dist, 1e-6)[:, None], chunk=chunk)
    tmap = jnp.asarray(tracked_map(family))
    hit = jnp.where(gid >= 0, tmap[jnp.maximum(gid, 0)], -1)
    return ((hit == owner) & (owner >= 0)) | (t >= dist - slack)


def object_boxes(family: str, fields, qpos):
    """Object centres (N, 3), rotations (N, 3, 3), half extents (N, 3) and top points (N, 3)."""
    lay = slot_maps(family)[0]
    pos, quat = truth.object_poses(lay, qpos)
    rot = truth.quat_to_mat(quat)
    half = fields["obj_half"]
    top = pos + jnp.einsum("nij,j->ni", rot, jnp.array([0.0, 0.0, TOP]),
                           precision="highest") * half[:, 2:3]
    return pos, rot, half, top


def sight_targets(family: str, fields, qpos, xpos):
    """The rays the object and openable rules cast: (targets (2N+O, 3), owner, slack).

    Objects: centre (slack: the box's largest half extent) and top point (slack 0.2 of its
    half height); openables: the openable geom's centre (slack: its largest half size)."""
    lay = slot_maps(family)[0]
    n = lay.cap.objects
    pos, _, half, top = object_boxes(family, fields, qpos)
    og = jnp.asarray(lay.openable_geoms)
    slots = jnp.arange(n)
    targets = jnp.concatenate([pos, top, xpos[og]])
    owner = jnp.concatenate([slots, slots, n + jnp.arange(lay.num_openables)])
    slack = jnp.concatenate([jnp.max(half, -1), 0.2 * half[:, 2],
                             jnp.max(fields["geom_size"][og], -1)])
    return targets, owner, slack


def seen_slots(family: str, sight, frame):
    """(objects (N,), openables (O,)) seen: some target of the slot is in sight and in frame."""
    n = slot_maps(family)[0].cap.objects
    ok = sight & frame
    return ok[:n] | ok[n:2 * n], ok[2 * n:]


def _box_distance(p, centre, rot, half):
    local = jnp.einsum("...ji,...j->...i", rot, p - centre, precision="highest")
    return jnp.linalg.norm(jnp.maximum(jnp.abs(local) - half, 0.0), axis=-1)


def pickup_choice(family: str, fields, qpos, xy, point, seen):
    """PICKUP's rule: (ok, slot) of the seen, reachable object nearest `point` (within
    `POINT_RADIUS` of its box)."""
    pos, rot, half, _ = object_boxes(family, fields, qpos)
    d_pt = _box_distance(point, pos, rot, half)
    cand = (fields["obj_valid"] & seen & (d_pt <= POINT_RADIUS)
            & (jnp.linalg.norm(pos[:, :2] - xy, axis=-1) <= REACH + jnp.max(half, -1)))
    return jnp.any(cand), jnp.argmin(jnp.where(cand, d_pt, jnp.inf))


def open_choice(family: str, fields, xpos, xmat, xy, point, seen):
    """OPEN_CLOSE's rule: (ok, openable slot) of the seen, reachable openable nearest `point`."""
    lay = slot_maps(family)[0]
    og = jnp.asarray(lay.openable_geoms)
    o_half = fields["geom_size"][og]
    d = _box_distance(point, xpos[og], xmat[og], o_half)
    cand = (fields["open_valid"] & seen & (d <= POINT_RADIUS)
            & (jnp.linalg.norm(xpos[og][:, :2] - xy, axis=-1) <= REACH + jnp.max(o_half, -1)))
    return jnp.any(cand), jnp.argmin(jnp.where(cand, d, jnp.inf))


def goal_ray(goal_pos, half):
    """The snap's sight ray: (target (1, 3), owner (1,) none, slack (1,))."""
    return goal_pos[None], jnp.array([-1]), (jnp.max(half) + GOAL_SLACK)[None]


def snap_ok(pose, point, goal_pos, goal_sight, fovy_deg: float):
    """RoomR's snap: the goal centre in frame, in sight (`goal_ray`) and within `REACH` of the
    agent's axis, and the pointed point within `SNAP_RADIUS` of it."""
    framed = in_frame(pose, goal_pos[None], fovy_deg)[0]
    near = jnp.linalg.norm(goal_pos[:2] - pose[:2]) <= REACH
    return goal_sight & framed & near & (jnp.linalg.norm(point - goal_pos) <= SNAP_RADIUS)


def open_target(cur, toggle, start):
    """The openness (qpos units) OPEN_CLOSE sets, RoomR 2023's toggle: every openable has two
    states, its unshuffle-start openness `start` and `toggle` (the goal openness for a changed
    openable, else a task's draw at least 0.2 away from the start, so that opening an
    unchanged openable makes it newly misplaced); the action goes to the other one."""
    return jnp.where(jnp.abs(cur - toggle) > 1e-6, toggle, start)


def held_quat(heading) -> jax.Array:
    """(4,) orientation of a held object: AI2-THOR turns an object it picks up to the agent's
    rotation, and the hand turns with the agent."""
    half_yaw = heading * (jnp.pi / 4)
    return jnp.stack([jnp.cos(half_yaw), 0.0, 0.0, jnp.sin(half_yaw)]).astype(jnp.float32)


def hand_position(xpos, xmat, table, pose, half, quat, chunk=None):
    """(3,) where the held object's centre is: AI2-THOR's hand, `HAND_FORWARD` along the
    optical axis and `HAND_BELOW` down the camera's frame, pulled back towards the camera when
    something nearer would overlap the object (AI2-THOR would refuse such a pickup instead)."""
    rot = camera_rotation(pose)  # columns: right, up, backward
    cam = pose[:3]
    offset = -HAND_FORWARD * rot[:, 2] - HAND_BELOW * rot[:, 1]
    dist = jnp.linalg.norm(offset)
    u = offset / dist
    t, _ = raycast(xpos, xmat, table, cam, u[None], chunk=chunk)
    # the half diagonal
    radius = jnp.linalg.norm(jnp.matmul(jnp.abs(truth.quat_to_mat(quat)), half,
                                        precision="highest"))
    d = jnp.clip(jnp.minimum(dist, t[0] - radius - HAND_CLEARANCE), 0.0, dist)
    return cam + d * u


def fall_rest(xpos, xmat, table, start, quat, half, chunk=None):
    """(qpos (7,), fall height ()) of an object let go at `start` with orientation `quat` that
    falls straight down: it rests on the highest surface under its footprint (its centre and
    the four corners of its horizontal extent, each cast downwards from the object's bottom),
    keeping its orientation. The physics settle then lets it tip, slide or knock what it lands
    on (RoomR's `DropHeldObjectAhead` runs AI2-THOR's physics at once)."""
    rot = truth.quat_to_mat(quat)
    ext = jnp.matmul(jnp.abs(rot), half, precision="highest")  # world-axis half extents
    corners = jnp.array([[0.0, 0.0], [1, 1], [1, -1], [-1, 1], [-1, -1]]) * 0.95 * ext[:2]
    bottom = start[2] - ext[2]

    def down(c):
        o = jnp.array([start[0] + c[0], start[1] + c[1], bottom])
        t, _ = raycast(xpos, xmat, table, o, jnp.array([[0.0, 0.0, -1.0]]), chunk=chunk)
        return jnp.where(jnp.isfinite(t[0]), bottom - t[0], 0.0)

    # five casts written out, not vmapped: a vmap of the caster's loop here, under the
    # sweep's two vmaps, trips XLA's HLO verifier on the CPU (jax 0.10)
    surface = jnp.clip(jnp.max(jnp.stack([down(corners[k]) for k in range(5)])), 0.0, bottom)
    rest = jnp.concatenate([jnp.array([start[0], start[1], surface + ext[2] + DROP_GAP]), quat])
    return rest, bottom - surface


def breaks(family_id, mass, fall_height, breakable) -> jax.Array:
    """() whether a dropped object breaks: it is of a breakable family (`breakable`, (F,) bool
    over the shape families) and its impulse on landing, mass times the speed of a free fall
    from `fall_height`, exceeds AI2-THOR's `BREAK_IMPULSE`."""
    speed = jnp.sqrt(2.0 * GRAVITY * jnp.maximum(fall_height, 0.0))
    return breakable[jnp.maximum(family_id, 0)] & (family_id >= 0) & (mass * speed > BREAK_IMPULSE)


def breakable_families() -> np.ndarray:
    """(F,) bool over `envs.objects.FAMILY_NAMES`: AI2-THOR's breakable types."""
    from envs.objects import FAMILY_NAMES

    return np.array([n in BREAKABLE_FAMILIES for n in FAMILY_NAMES])
