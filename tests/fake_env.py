"""A tiny box-world simulator for the exploration tests (independent of ``envs``).

Rooms are axis-aligned boxes (4 walls, furniture, small objects) in fixed slots; the camera
model, pose and action ids are those of docs/CONVENTIONS.md, written out again here. Depth is
the distance along the ray, from an analytic ray-box (slab) intersection plus the floor plane.
The agent is a 0.2 m disc on a 0.25 m lattice; a move that would make the disc overlap a box
fails. The state tracks, per box, the smallest horizontal camera-to-hit distance it was seen
from (the ground-truth "seen within epsilon_d" metric).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from envs.env import Observation

CAM_Z = 1.5
RADIUS = 0.2
STEP = 0.25
N_SLOTS = 17  # 4 walls, 3 furniture, 8 small, 2 spare (obstacles placed by tests)


class Room(NamedTuple):
    boxes: jnp.ndarray  # (N, 6) x0, y0, z0, x1, y1, z1
    valid: jnp.ndarray  # (N,) bool
    small: jnp.ndarray  # (N,) bool, the small objects
    rgb: jnp.ndarray  # (N, 3) uint8


class EnvState(NamedTuple):
    pose: jnp.ndarray  # (5,)
    success: jnp.ndarray
    done: jnp.ndarray
    seen: jnp.ndarray  # (N,) min horizontal distance each box was hit from
    depth: jnp.ndarray
    rgb: jnp.ndarray


def _overlaps(b, boxes, pad=0.0):
    return any(
        b[0] < o[3] + pad and o[0] < b[3] + pad and b[1] < o[4] + pad and o[1] < b[4] + pad
        for o in boxes
    )


def _disc_hits(xy, boxes):
    for o in boxes:
        dx = max(o[0] - xy[0], 0.0, xy[0] - o[3])
        dy = max(o[1] - xy[1], 0.0, xy[1] - o[4])
        if dx * dx + dy * dy < RADIUS**2:
            return True
    return False


def make_room(rng: np.random.Generator, size=None, n_furn=3, n_small=8):
    """Random room [0, W] x [0, D]; returns ``(Room, start_pose (5,))`` (pitch 0)."""
    w, d = size if size is not None else rng.choice(np.arange(3.0, 6.01, 0.25), 2)
    boxes = [
        (-0.1, -0.1, 0.0, 0.0, d + 0.1, 2.5),
        (w, -0.1, 0.0, w + 0.1, d + 0.1, 2.5),
        (0.0, -0.1, 0.0, w, 0.0, 2.5),
        (0.0, d, 0.0, w, d + 0.1, 2.5),
    ]
    furn = []
    for _ in range(200):
        if len(furn) == n_furn:
            break
        sx, sy = rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.9)
        x0, y0 = rng.uniform(0.0, w - sx), rng.uniform(0.0, d - sy)
        b = (x0, y0, 0.0, x0 + sx, y0 + sy, rng.uniform(0.4, 1.0))
        if not _overlaps(b, furn, pad=0.6):
            furn.append(b)
    small = []
    for _ in range(500):
        if len(small) == n_small:
            break
        s, h = rng.uniform(0.1, 0.2), rng.uniform(0.1, 0.25)
        if furn and rng.random() < 0.4:  # on a furniture top
            f = furn[rng.integers(len(furn))]
            if f[3] - f[0] < s or f[4] - f[1] < s:
                continue
            x0, y0 = rng.uniform(f[0], f[3] - s), rng.uniform(f[1], f[4] - s)
            b = (x0, y0, f[5], x0 + s, y0 + s, f[5] + h)
        else:
            x0, y0 = rng.uniform(0.05, w - s - 0.05), rng.uniform(0.05, d - s - 0.05)
            b = (x0, y0, 0.0, x0 + s, y0 + s, h)
            if _overlaps(b, furn, pad=0.05):
                continue
        if not _overlaps(b, small, pad=0.05):
            small.append(b)
    solid = boxes + furn + small
    starts = [
        (x, y)
        for x in np.arange(STEP, w - 0.2, STEP)
        for y in np.arange(STEP, d - 0.2, STEP)
        if not _disc_hits((x, y), solid)
    ]
    sx, sy = starts[rng.integers(len(starts))]
    arr = np.zeros((N_SLOTS, 6), np.float32)
    arr[: len(solid)] = solid
    valid = np.arange(N_SLOTS) < len(solid)
    is_small = (np.arange(N_SLOTS) >= len(boxes) + len(furn)) & valid
    rgb = rng.integers(0, 256, (N_SLOTS, 3)).astype(np.uint8)
    room = Room(jnp.asarray(arr), jnp.asarray(valid), jnp.asarray(is_small), jnp.asarray(rgb))
    heading = rng.integers(4)
    return room, np.array([sx, sy, CAM_Z, heading * math.pi / 2, 0.0], np.float32)


def add_box(room: Room, slot: int, box) -> Room:
    """A room with one more (spare-slot) box, e.g. an obstacle placed for the unshuffle."""
    return room._replace(
        boxes=room.boxes.at[slot].set(jnp.asarray(box, jnp.float32)),
        valid=room.valid.at[slot].set(True),
    )


def rays(pose, hw: int, fovy_deg: float = 90.0):
    """(H, W, 3) unit world rays of CONVENTIONS.md."""
    yaw, p = pose[3], pose[4]
    f = jnp.stack([jnp.cos(p) * jnp.cos(yaw), jnp.cos(p) * jnp.sin(yaw), jnp.sin(p)])
    r = jnp.stack([jnp.sin(yaw), -jnp.cos(yaw), 0.0 * yaw])
    rot = jnp.stack([r, jnp.cross(r, f), -f], axis=1)
    f_px = (hw / 2) / math.tan(math.radians(fovy_deg) / 2)
    c = jnp.arange(hw) + 0.5 - hw / 2
    jj, ii = jnp.meshgrid(c, c, indexing="xy")
    d = jnp.stack([jj, -ii, jnp.full_like(jj, -f_px)], -1)
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    return d @ rot.T


def render(room: Room, pose, hw: int, max_range: float = 20.0):
    """Ray depth (H, W), hit box id (H, W) (-1 floor or nothing), rgb (H, W, 3) uint8."""
    d = rays(pose, hw)
    o = pose[:3]
    safe = jnp.where(jnp.abs(d) < 1e-9, 1e-9, d)
    t0 = (room.boxes[:, :3] - o) / safe[..., None, :]
    t1 = (room.boxes[:, 3:] - o) / safe[..., None, :]
    tn = jnp.minimum(t0, t1).max(-1)
    tf = jnp.maximum(t0, t1).min(-1)
    hit = room.valid & (tn <= tf) & (tn > 0)
    t_box = jnp.where(hit, tn, jnp.inf)
    t_floor = jnp.where(d[..., 2] < 0, -o[2] / safe[..., 2], jnp.inf)
    t_all = jnp.concatenate([t_box, t_floor[..., None]], -1)
    k = jnp.argmin(t_all, -1)
    t = jnp.min(t_all, -1)
    n = room.boxes.shape[0]
    hid = jnp.where(jnp.isfinite(t) & (k < n), k, -1)
    depth = jnp.minimum(t, max_range).astype(jnp.float32)
    colour = jnp.where((hid >= 0)[..., None], room.rgb[jnp.clip(hid, 0)], jnp.uint8(128))
    shade = jnp.clip(1.0 - depth / 10.0, 0.2, 1.0)[..., None]
    return depth, hid, (colour * shade).astype(jnp.uint8), d


def _observe(room, pose, seen, hw):
    depth, hid, rgb, d = render(room, pose, hw)
    horiz = depth * jnp.linalg.norm(d[..., :2], axis=-1)
    per = jnp.where(hid[..., None] == jnp.arange(room.boxes.shape[0]), horiz[..., None], jnp.inf)
    return depth, rgb, jnp.minimum(seen, per.min(axis=(0, 1)))


def reset(room: Room, pose, hw: int = 16) -> EnvState:
    seen = jnp.full(room.boxes.shape[0], jnp.inf, jnp.float32)
    pose = jnp.asarray(pose, jnp.float32)
    depth, rgb, seen = _observe(room, pose, seen, hw)
    return EnvState(pose, jnp.bool_(True), jnp.bool_(False), seen, depth, rgb)


def obs(state: EnvState) -> Observation:
    return Observation(rgb=state.rgb, depth=state.depth, pose=state.pose,
                       action_success=state.success, holding=jnp.bool_(False))


def collides(room: Room, xy):
    dx = jnp.maximum(jnp.maximum(room.boxes[:, 0] - xy[0], xy[0] - room.boxes[:, 3]), 0.0)
    dy = jnp.maximum(jnp.maximum(room.boxes[:, 1] - xy[1], xy[1] - room.boxes[:, 4]), 0.0)
    return jnp.any(room.valid & (dx * dx + dy * dy < RADIUS**2))


def step(room: Room, state: EnvState, action, hw: int = 16) -> EnvState:
    """Apply one action id (0 move, 1/2 rotate, 3/4 look, 8 done; others fail)."""
    x, y, z, yaw, pitch = state.pose
    h = jnp.round(yaw / (math.pi / 2))
    k = jnp.round(pitch / (math.pi / 6))
    xy = jnp.stack([x, y]) + STEP * jnp.stack([jnp.round(jnp.cos(yaw)), jnp.round(jnp.sin(yaw))])
    move_ok = ~collides(room, xy)
    ok = jnp.select(
        [action == 0, (action == 1) | (action == 2), action == 3, action == 4, action == 8],
        [move_ok, True, k + 1 <= 1, k - 1 >= -2, True],
        False,
    )
    new_xy = jnp.where((action == 0) & ok, xy, jnp.stack([x, y]))
    h = jnp.mod(h + jnp.where(action == 1, 1, 0) - jnp.where(action == 2, 1, 0), 4)
    k = k + jnp.where(ok & (action == 3), 1, 0) - jnp.where(ok & (action == 4), 1, 0)
    pose = jnp.stack([new_xy[0], new_xy[1], z, h * math.pi / 2, k * math.pi / 6])
    pose = jnp.where(state.done, state.pose, pose).astype(jnp.float32)
    depth, rgb, seen = _observe(room, pose, state.seen, hw)
    return EnvState(
        pose, jnp.where(state.done, state.success, ok), state.done | (action == 8), seen, depth, rgb
    )
