"""RoomR rearrangement metrics from ground truth: per-object energy and episode metrics.

Follows the RoomR definitions (ai2thor-rearrangement, ``pose_difference_energy`` and the
unshuffle task metrics) exactly, written for one room and ``vmap``-ed outside.

Numerical rules (float32 throughout):
- An object energy below ``ENERGY_EPS`` (1e-6) is set to exactly 0. This makes an IoU of
  exactly 0.5 (energy term ``0.5 * max(1 - 0.5 / 0.5, 0) = 0``) give energy 0 even when float32
  rounding leaves the computed IoU a few ulps under 0.5. Since an energy is either 0 or at
  least 1e-6 after this rule, "misplaced" is ``energy > 0`` and "success" is "every end
  energy is exactly 0", with no further tolerance.
- Openness: misplaced iff ``|goal - current| > 0.2 + OPENNESS_EPS`` (1e-6), so a difference of
  exactly 0.2 is never misplaced whatever the float32 rounding of the two values (0.3 - 0.1
  rounds to 0.20000001 in float32). Shuffles must change openness by more than 0.2 + 1e-6.
- Episode ratios with a zero denominator: ``fixed_strict`` is 1 when nothing was initially
  misplaced and nothing is newly misplaced (RoomR's ``prop_fixed = 1`` convention), else 0;
  ``misplaced`` and ``energy_remaining`` are NaN then (RoomR leaves them out), so average
  them with ``nanmean``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

IOU_GRID = 13  # points per edge of the current box in the sampled IoU
FACE_TOL = 1e-3  # m, tolerance on each face of the goal box
MIN_IOU = 0.5  # IoU at which the IoU energy term reaches 0
OPEN_TOL = 0.2  # openness difference above which an openable is misplaced
POS_BARRIER = 2.0  # m, corner distance at which the distance term saturates
SHORTCUT_POS = 1e-2  # m, centre distance under which IoU is taken as 1 ...
SHORTCUT_ROT = 10.0  # ... when the RoomR rotation difference is also under this
ENERGY_EPS = 1e-6  # energies below this are exactly 0
OPENNESS_EPS = 1e-6  # float32 slack on the openness threshold

_ROTVEC_TO_ROOMR = 180.0 / (2.0 * jnp.pi)  # RoomR's factor: half of degrees

# Local corner signs: corner k has x sign from bit 0, y from bit 1, z from bit 2 (0 -> -1).
_CORNER_SIGNS = jnp.array(
    [[1.0 if (k >> a) & 1 else -1.0 for a in range(3)] for k in range(8)], jnp.float32
)  # (8, 3)

# Sample points in the unit cube [-1, 1]^3 at cell centres (k + 0.5) / 13 of each edge.
_LIN = (jnp.arange(IOU_GRID, dtype=jnp.float32) + 0.5) / IOU_GRID * 2.0 - 1.0
_GRID = jnp.stack(jnp.meshgrid(_LIN, _LIN, _LIN, indexing="ij"), -1).reshape(-1, 3)  # (2197, 3)


def box_corners(center: jax.Array, rotation: jax.Array, half_extents: jax.Array) -> jax.Array:
    """Corners of an oriented box.

    Args:
        center: (3,) box centre in the world.
        rotation: (3, 3) world-from-box rotation (columns are the box axes).
        half_extents: (3,) half sizes along the box axes.

    Returns:
        (8, 3) corners; corner k has local sign (-1 or +1) along x from bit 0 of k, along y
        from bit 1 and along z from bit 2 (0 -> -1, 1 -> +1).
    """
    local = _CORNER_SIGNS * jnp.asarray(half_extents, jnp.float32)  # (8, 3)
    return jnp.asarray(center, jnp.float32) + jnp.matmul(
        local, jnp.asarray(rotation, jnp.float32).T, precision="highest")


def box_volume(half_extents: jax.Array) -> jax.Array:
    """Volume () of a box with (3,) half extents."""
    return 8.0 * jnp.prod(jnp.asarray(half_extents, jnp.float32))


def sampled_iou(
    center_a: jax.Array,
    rot_a: jax.Array,
    half_a: jax.Array,
    center_b: jax.Array,
    rot_b: jax.Array,
    half_b: jax.Array,
) -> jax.Array:
    """RoomR's sampled IoU of two oriented boxes, a = current, b = goal.

    A 13x13x13 grid of cell centres inside box a is tested against box b (``> -h - 1 mm`` and
    ``<= h + 1 mm`` in b's frame); that fraction times vol(a) is the intersection.

    Args:
        center_a, rot_a, half_a: current box: (3,), (3, 3) world-from-box, (3,).
        center_b, rot_b, half_b: goal box, same shapes.

    Returns:
        () IoU in [0, 1]; 0 when both boxes have zero volume.
    """
    half_a = jnp.asarray(half_a, jnp.float32)
    half_b = jnp.asarray(half_b, jnp.float32)
    rot_a = jnp.asarray(rot_a, jnp.float32)
    rot_b = jnp.asarray(rot_b, jnp.float32)
    # Points of a, expressed directly in b's frame: R_b^T (c_a - c_b + R_a p).
    rel_rot = jnp.matmul(rot_b.T, rot_a, precision="highest")  # (3, 3) b-from-a
    rel_pos = jnp.matmul(rot_b.T, jnp.asarray(center_a, jnp.float32)
                         - jnp.asarray(center_b, jnp.float32), precision="highest")
    pts = rel_pos + jnp.matmul(_GRID * half_a, rel_rot.T, precision="highest")  # (2197, 3)
    inside = jnp.all((pts > -half_b - FACE_TOL) & (pts <= half_b + FACE_TOL), axis=-1)
    vol_a = box_volume(half_a)
    vol_b = box_volume(half_b)
    inter = vol_a * jnp.mean(inside.astype(jnp.float32))
    union = vol_a + vol_b - inter
    return jnp.where(union > 0.0, inter / jnp.where(union > 0.0, union, 1.0), 0.0)


def _quaternion_wxyz(rot: jax.Array) -> jax.Array:
    """Unit quaternion (4,) (w, x, y, z), w >= 0, of a (3, 3) rotation; branch-free Shepperd."""
    m = jnp.asarray(rot, jnp.float32)
    m00, m11, m22 = m[0, 0], m[1, 1], m[2, 2]
    trace = jnp.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22]
    )
    a21, a02, a10 = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
    s01, s02, s12 = m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1]
    # Each row is 4 * q_k * q scaled: row k is well conditioned when trace[k] is largest.
    cands = jnp.stack(
        [
            jnp.stack([trace[0], a21, a02, a10]),
            jnp.stack([a21, trace[1], s01, s02]),
            jnp.stack([a02, s01, trace[2], s12]),
            jnp.stack([a10, s02, s12, trace[3]]),
        ]
    )  # (4, 4)
    q = cands[jnp.argmax(trace)]
    q = q / jnp.linalg.norm(q)  # the best row has norm >= 1, never 0
    return jnp.where(q[0] < 0.0, -q, q)


def rotation_vector(rot: jax.Array) -> jax.Array:
    """Rotation vector (3,) (axis * angle, angle in [0, pi]) of a (3, 3) rotation; NaN-free."""
    q = _quaternion_wxyz(rot)
    w, v = q[0], q[1:]
    sin_half = jnp.linalg.norm(v)
    angle = 2.0 * jnp.arctan2(sin_half, w)
    small = sin_half < 1e-6
    scale = jnp.where(small, 2.0 / jnp.maximum(w, 0.5), angle / jnp.where(small, 1.0, sin_half))
    return scale * v


def rotation_difference_roomr(rot_goal: jax.Array, rot_cur: jax.Array) -> jax.Array:
    """RoomR's rotation difference: L1 norm of rotvec(R_goal R_cur^T) times 180 / (2 pi).

    The factor makes it half of degrees (a RoomR quirk we keep): 15 deg about z gives 7.5.

    Args:
        rot_goal: (3, 3) goal world-from-box rotation.
        rot_cur: (3, 3) current world-from-box rotation.

    Returns:
        () rotation difference, >= 0.
    """
    rel = jnp.matmul(jnp.asarray(rot_goal, jnp.float32), jnp.asarray(rot_cur, jnp.float32).T,
                     precision="highest")
    return _ROTVEC_TO_ROOMR * jnp.sum(jnp.abs(rotation_vector(rel)))


def object_energy(
    goal_center: jax.Array,
    goal_rotation: jax.Array,
    goal_half_extents: jax.Array,
    cur_center: jax.Array,
    cur_rotation: jax.Array,
    cur_half_extents: jax.Array,
    goal_openness: jax.Array,
    cur_openness: jax.Array,
    pickupable: jax.Array,
    has_openness: jax.Array,
    broken_or_missing: jax.Array,
) -> jax.Array:
    """RoomR energy of one object, in [0, 1] (0 = in its goal state).

    Broken or missing: 1. Pickupable or without openness: ``0.5 * max(1 - IoU / 0.5, 0) +
    0.5 * d`` (IoU = 1 when centres are < 1 cm apart and the rotation difference is < 10;
    ``d = 0`` when IoU > 0, else min corner distance / 2 m capped at 1). Openable and not
    pickupable: 1 when the openness differs by more than 0.2, else 0. See the module notes.

    Args:
        goal_center, goal_rotation, goal_half_extents: goal box, (3,), (3, 3), (3,).
        cur_center, cur_rotation, cur_half_extents: current box, same shapes.
        goal_openness, cur_openness: () openness in [0, 1].
        pickupable, has_openness, broken_or_missing: () bool.

    Returns:
        () float32 energy.
    """
    goal_center = jnp.asarray(goal_center, jnp.float32)
    cur_center = jnp.asarray(cur_center, jnp.float32)
    shortcut = (jnp.linalg.norm(goal_center - cur_center) < SHORTCUT_POS) & (
        rotation_difference_roomr(goal_rotation, cur_rotation) < SHORTCUT_ROT
    )
    iou = sampled_iou(
        cur_center, cur_rotation, cur_half_extents, goal_center, goal_rotation, goal_half_extents
    )
    iou = jnp.where(shortcut, 1.0, iou)
    iou_term = jnp.maximum(1.0 - iou / MIN_IOU, 0.0)
    goal_corners = box_corners(goal_center, goal_rotation, goal_half_extents)
    cur_corners = box_corners(cur_center, cur_rotation, cur_half_extents)
    gaps = goal_corners[:, None, :] - cur_corners[None, :, :]  # (8, 8, 3)
    min_dist = jnp.sqrt(jnp.min(jnp.sum(gaps * gaps, axis=-1)))
    dist_term = jnp.where(iou > 0.0, 0.0, jnp.minimum(min_dist / POS_BARRIER, 1.0))
    pose_energy = 0.5 * iou_term + 0.5 * dist_term

    open_diff = jnp.abs(jnp.asarray(goal_openness, jnp.float32) - cur_openness)
    open_energy = (open_diff > OPEN_TOL + OPENNESS_EPS).astype(jnp.float32)

    energy = jnp.where(pickupable | ~has_openness, pose_energy, open_energy)
    energy = jnp.where(broken_or_missing, 1.0, energy)
    energy = jnp.clip(energy, 0.0, 1.0)
    return jnp.where(energy < ENERGY_EPS, 0.0, energy).astype(jnp.float32)


def room_energies(goal_state: dict, cur_state: dict) -> jax.Array:
    """Energies (N,) of every object slot of one room; invalid slots get 0.

    Args:
        goal_state, cur_state: dicts with ``center (N, 3)``, ``rotation (N, 3, 3)``,
            ``half_extents (N, 3)``, ``openness (N,)``, ``missing (N,) bool``; the goal also
            holds ``pickupable``, ``has_openness`` and ``valid`` (N,) bool. ``missing`` is
            read from ``cur_state`` (broken or missing now).

    Returns:
        (N,) float32 energies.
    """
    energies = jax.vmap(object_energy)(
        goal_state["center"],
        goal_state["rotation"],
        goal_state["half_extents"],
        cur_state["center"],
        cur_state["rotation"],
        cur_state["half_extents"],
        goal_state["openness"],
        cur_state["openness"],
        jnp.asarray(goal_state["pickupable"], bool),
        jnp.asarray(goal_state["has_openness"], bool),
        jnp.asarray(cur_state["missing"], bool),
    )
    return jnp.where(jnp.asarray(goal_state["valid"], bool), energies, 0.0)


def episode_metrics(
    start_energy: jax.Array, end_energy: jax.Array, valid: jax.Array
) -> dict[str, jax.Array]:
    """RoomR episode metrics from per-object energies of one room.

    Args:
        start_energy: (N,) energies at the start of the unshuffle phase.
        end_energy: (N,) energies at its end.
        valid: (N,) bool mask of real object slots.

    Returns:
        Flat dict of () values: ``success`` (1.0 iff every end energy is 0), ``fixed_strict``,
        ``fixed`` (non-strict), ``misplaced`` (end / initially misplaced, may exceed 1),
        ``energy_remaining``, ``num_initially_misplaced``, ``num_misplaced`` (at the end),
        ``num_fixed``, ``num_newly_misplaced``, ``start_energy_total``, ``end_energy_total``;
        and the (N,) ``start_energy`` and ``end_energy`` (0 on invalid slots). Zero
        denominators follow the module notes.
    """
    valid = jnp.asarray(valid, bool)
    start_energy = jnp.where(valid, jnp.asarray(start_energy, jnp.float32), 0.0)
    end_energy = jnp.where(valid, jnp.asarray(end_energy, jnp.float32), 0.0)
    start_mis = valid & (start_energy > 0.0)
    end_mis = valid & (end_energy > 0.0)
    n_init = jnp.sum(start_mis).astype(jnp.int32)
    n_end = jnp.sum(end_mis).astype(jnp.int32)
    n_fixed = n_init - jnp.sum(start_mis & end_mis).astype(jnp.int32)
    n_new = jnp.sum(end_mis & ~start_mis).astype(jnp.int32)
    start_total = jnp.sum(start_energy)
    end_total = jnp.sum(end_energy)

    n_init_f = jnp.maximum(n_init, 1).astype(jnp.float32)
    fixed = jnp.where(n_init > 0, n_fixed / n_init_f, 1.0)
    nan = jnp.float32(jnp.nan)
    return {
        "success": jnp.all(end_energy == 0.0).astype(jnp.float32),
        "fixed_strict": jnp.where(n_new == 0, fixed, 0.0).astype(jnp.float32),
        "fixed": fixed.astype(jnp.float32),
        "misplaced": jnp.where(n_init > 0, n_end / n_init_f, nan).astype(jnp.float32),
        "energy_remaining": jnp.where(
            start_total > 0.0, end_total / jnp.where(start_total > 0.0, start_total, 1.0), nan
        ).astype(jnp.float32),
        "num_initially_misplaced": n_init,
        "num_misplaced": n_end,
        "num_fixed": n_fixed,
        "num_newly_misplaced": n_new,
        "start_energy_total": start_total,
        "end_energy_total": end_total,
        "start_energy": start_energy,
        "end_energy": end_energy,
    }


def compute_metrics(goal_state: dict, start_state: dict, end_state: dict) -> dict[str, jax.Array]:
    """RoomR metrics of one episode from three object states of one room (vmap over rooms).

    Args:
        goal_state: walkthrough (goal) state; dict of ``center (N, 3)``, ``rotation (N, 3, 3)``,
            ``half_extents (N, 3)``, ``openness (N,)``, ``pickupable``, ``has_openness``,
            ``missing``, ``valid`` (N,) bool. Its ``pickupable``, ``has_openness`` and
            ``valid`` are used for all three states.
        start_state: state at the start of the unshuffle phase, same keys.
        end_state: state at its end, same keys.

    Returns:
        The dict of :func:`episode_metrics`.
    """
    start = room_energies(goal_state, start_state)
    end = room_energies(goal_state, end_state)
    return episode_metrics(start, end, goal_state["valid"])
