"""RoomR metrics: hand-computed energies, episode metrics, and independent references."""

import itertools

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from envs import metrics

EYE = np.eye(3, dtype=np.float32)
UNIT = np.full(3, 0.5, np.float32)  # half extents of a 1 m cube

_iou = jax.jit(metrics.sampled_iou)
_rot_diff = jax.jit(metrics.rotation_difference_roomr)
_energy = jax.jit(metrics.object_energy)
_episode = jax.jit(metrics.episode_metrics)


def rot_z(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix().astype(np.float32)


def pose_energy(goal, cur):
    """Energy of a pickupable object; goal and cur are (center, rotation, half_extents)."""
    return float(_energy(*goal, *cur, 0.0, 0.0, True, False, False))


def box(center, rotation=EYE, half=UNIT):
    return (
        np.asarray(center, np.float32),
        np.asarray(rotation, np.float32),
        np.asarray(half, np.float32),
    )


# ---------------------------------------------------------------- boxes and IoU


def test_box_corners_order_follows_bits():
    half = np.array([1.0, 2.0, 3.0], np.float32)
    corners = np.asarray(metrics.box_corners(np.zeros(3), EYE, half))
    for k in range(8):
        signs = [1.0 if (k >> a) & 1 else -1.0 for a in range(3)]
        np.testing.assert_allclose(corners[k], np.array(signs) * half)
    rot, center = rot_z(90), np.array([1.0, 0.0, 0.5])
    rotated = np.asarray(metrics.box_corners(center, rot, half))
    np.testing.assert_allclose(rotated[1], center + rot @ np.array([1.0, -2.0, -3.0]), atol=1e-6)


def test_identical_boxes_iou_one_energy_zero():
    rot = Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix()
    b = box([0.2, -1.0, 0.7], rot, [0.3, 0.1, 0.05])
    assert float(_iou(*b, *b)) == pytest.approx(1.0, abs=1e-6)
    assert pose_energy(b, b) == 0.0


def test_translation_5mm_takes_shortcut():
    assert pose_energy(box([0, 0, 0]), box([0.005, 0, 0])) == 0.0
    # A 4 mm thin slab moved 5 mm across: sampled IoU is 0, the shortcut still gives IoU 1.
    thin = [0.002, 0.5, 0.5]
    goal, cur = box([0, 0, 0], half=thin), box([0.005, 0, 0], half=thin)
    assert float(_iou(*cur, *goal)) == 0.0
    assert pose_energy(goal, cur) == 0.0
    # Just over 1 cm: no shortcut, IoU 0, nearest corners 6 mm apart.
    far = box([0.0105, 0, 0], half=thin)
    assert pose_energy(goal, far) == pytest.approx(0.5 + 0.5 * 0.0065 / 2.0, abs=1e-6)


@pytest.mark.parametrize("k", list(range(14)))
def test_unit_cubes_offset_by_k_thirteenths(k):
    goal, cur = box([0.3, -0.2, 0.5]), box([0.3 + k / 13, -0.2, 0.5])
    frac = (13 - k) / 13  # sampled intersection of two unit cubes
    expected = frac / (2.0 - frac)
    assert float(_iou(*cur, *goal)) == pytest.approx(expected, abs=1e-6)
    if k == 0:
        assert pose_energy(goal, cur) == 0.0
    elif k < 13:
        assert pose_energy(goal, cur) == pytest.approx(0.5 * max(1 - expected / 0.5, 0), abs=1e-6)
    else:  # faces touch: IoU 0 and the nearest corners coincide (d = 0)
        assert pose_energy(goal, cur) == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize("scale", [1.0, 0.3, 0.37, 0.7, 0.9, 1.1, 2.9])
def test_iou_exactly_half_gives_zero_energy(scale):
    # Current box is the upper half of the goal box: all samples inside, vol_a = vol_b / 2.
    goal = box([0.1, 0.2, 0.3], half=np.array([0.5, 0.5, 0.5]) * scale)
    cur = box([0.1, 0.2, 0.3 + 0.25 * scale], half=np.array([0.5, 0.5, 0.25]) * scale)
    assert float(_iou(*cur, *goal)) == pytest.approx(0.5, abs=1e-6)
    assert pose_energy(goal, cur) == 0.0
    # Slightly less than half: IoU 0.48, energy 0.5 * (1 - 0.96) = 0.02.
    cur = box([0.1, 0.2, 0.3 + 0.26 * scale], half=np.array([0.5, 0.5, 0.24]) * scale)
    assert pose_energy(goal, cur) == pytest.approx(0.02, abs=1e-5)


def test_rotation_90_about_z_of_non_cube():
    half = [0.5, 0.25, 0.25]
    goal, cur = box([0, 0, 1], half=half), box([0, 0, 1], rot_z(90), half)
    assert float(_rot_diff(goal[1], cur[1])) == pytest.approx(45.0, abs=1e-3)
    # 7 of 13 columns of the rotated box fall inside: IoU = (7/13) / (2 - 7/13) = 7/19.
    assert float(_iou(*cur, *goal)) == pytest.approx(7 / 19, abs=1e-6)
    assert pose_energy(goal, cur) == pytest.approx(5 / 38, abs=1e-6)


def test_rotation_15_about_z_takes_shortcut_quirk():
    stick = [1.0, 0.01, 0.01]
    goal, cur = box([0, 0, 1], half=stick), box([0, 0, 1], rot_z(15), stick)
    assert float(_rot_diff(goal[1], cur[1])) == pytest.approx(7.5, abs=1e-3)
    assert float(_iou(*cur, *goal)) < 0.5  # the sampled IoU alone would give energy > 0
    assert pose_energy(goal, cur) == 0.0
    turned = box([0, 0, 1], rot_z(25), stick)  # 12.5 >= 10: no shortcut
    assert pose_energy(goal, turned) > 0.0


@pytest.mark.parametrize("offset,expected", [(1.5, 0.625), (3.0, 1.0), (10.0, 1.0)])
def test_far_apart_boxes_use_corner_distance(offset, expected):
    # Unit cubes: nearest corners are offset - 1 m apart; d = min((offset - 1) / 2, 1).
    assert pose_energy(box([0, 0, 0]), box([offset, 0, 0])) == pytest.approx(expected, abs=1e-6)


# ---------------------------------------------------------------- openness and broken


def openable_energy(goal_open, cur_open, pickupable=False, broken=False):
    b = box([0, 0, 0])
    return float(_energy(*b, *b, goal_open, cur_open, pickupable, True, broken))


@pytest.mark.parametrize("goal_open,cur_open", [(0.3, 0.1), (0.7, 0.5), (0.0, 0.2), (1.0, 0.8)])
def test_openness_difference_of_exactly_point_two_is_not_misplaced(goal_open, cur_open):
    assert openable_energy(goal_open, cur_open) == 0.0
    assert openable_energy(cur_open, goal_open) == 0.0


@pytest.mark.parametrize("goal_open,cur_open", [(0.3, 0.09), (0.71, 0.5), (0.0, 0.21), (1.0, 0.0)])
def test_openness_difference_over_point_two_is_misplaced(goal_open, cur_open):
    assert openable_energy(goal_open, cur_open) == 1.0


def test_pickupable_openable_uses_pose_not_openness():
    assert openable_energy(1.0, 0.0, pickupable=True) == 0.0


def test_broken_or_missing_is_one():
    assert openable_energy(0.5, 0.5, broken=True) == 1.0
    b = box([0, 0, 0])
    assert float(_energy(*b, *b, 0.0, 0.0, True, False, True)) == 1.0


# ---------------------------------------------------------------- episode metrics


def episode(start, end, valid=None):
    start, end = np.asarray(start, np.float32), np.asarray(end, np.float32)
    valid = np.ones(start.shape, bool) if valid is None else np.asarray(valid)
    return {k: np.asarray(v) for k, v in _episode(start, end, valid).items()}


def test_episode_all_fixed_is_success():
    m = episode([0.5, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0])
    assert m["success"] == 1.0 and m["fixed_strict"] == 1.0 and m["misplaced"] == 0.0
    assert m["energy_remaining"] == 0.0 and m["num_initially_misplaced"] == 2


def test_episode_newly_misplaced_zeroes_fixed_strict():
    m = episode([0.5, 1.0, 0.0, 0.0], [0.0, 0.0, 0.3, 0.0])
    assert m["num_fixed"] == 2 and m["fixed"] == 1.0
    assert m["num_newly_misplaced"] == 1 and m["fixed_strict"] == 0.0
    assert m["success"] == 0.0 and m["misplaced"] == pytest.approx(0.5)
    assert m["energy_remaining"] == pytest.approx(0.3 / 1.5)


def test_episode_partial_fix_misplaced_over_one_and_energy_remaining():
    m = episode([0.5, 1.0, 0.0, 0.0, 0.0], [0.0, 0.8, 1.0, 0.25, 0.0])
    assert m["fixed"] == pytest.approx(0.5) and m["fixed_strict"] == 0.0
    assert m["num_misplaced"] == 3 and m["misplaced"] == pytest.approx(1.5)
    assert m["energy_remaining"] == pytest.approx(2.05 / 1.5)
    assert m["end_energy_total"] == pytest.approx(2.05) and m["start_energy_total"] == 1.5
    m = episode([0.5, 1.0, 0.0], [0.0, 0.8, 0.0])  # one of two fixed, nothing new
    assert m["fixed_strict"] == pytest.approx(0.5)
    assert m["energy_remaining"] == pytest.approx(0.8 / 1.5)


def test_episode_invalid_slots_are_ignored():
    m = episode([0.5, 1.0, 0.7], [0.0, 0.0, 0.9], valid=[True, True, False])
    assert m["success"] == 1.0 and m["num_initially_misplaced"] == 2
    assert m["end_energy"][2] == 0.0 and m["fixed_strict"] == 1.0


def test_episode_nothing_initially_misplaced():
    m = episode([0.0, 0.0], [0.0, 0.0])
    assert m["fixed_strict"] == 1.0 and m["success"] == 1.0
    assert np.isnan(m["misplaced"]) and np.isnan(m["energy_remaining"])
    assert episode([0.0, 0.0], [0.0, 0.4])["fixed_strict"] == 0.0


# ---------------------------------------------------------------- references


rotations = (
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: Rotation.from_quat(q).as_matrix())
)


@settings(max_examples=60, deadline=None)
@given(rotations, rotations)
def test_rotation_difference_matches_scipy(rot_goal, rot_cur):
    ref = np.abs(Rotation.from_matrix(rot_goal @ rot_cur.T).as_rotvec()).sum() * 180 / (2 * np.pi)
    got = float(_rot_diff(rot_goal.astype(np.float32), rot_cur.astype(np.float32)))
    assert got == pytest.approx(ref, abs=2e-3)


@pytest.mark.parametrize(
    "rotvec",
    [
        [0, 0, 0],
        [1e-7, 0, 0],
        [0, 0, 1e-4],
        [0, 0, np.pi],
        [np.pi / 2**0.5, np.pi / 2**0.5, 0],
        [0, np.pi - 1e-4, 0],
        [2.0, -1.0, 1.5],
    ],
)
def test_rotation_difference_safe_near_zero_and_pi(rotvec):
    rot = Rotation.from_rotvec(rotvec).as_matrix().astype(np.float32)
    got = float(_rot_diff(rot, EYE))
    assert np.isfinite(got)
    # L1 norm of a rotation vector is invariant under the axis flip at pi.
    ref = np.abs(Rotation.from_matrix(rot.astype(np.float64)).as_rotvec()).sum() * 180 / (2 * np.pi)
    assert got == pytest.approx(ref, abs=2e-3)


def numpy_sampled_iou(cur, goal):
    """Independent reference: trilinear grid from corners, convex-hull face planes, hull volumes."""

    def corners(center, rot, half):
        signs = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))  # x slowest here
        return center + (signs * half) @ rot.T, signs

    cur_c, signs = corners(*[np.asarray(x, np.float64) for x in cur])
    goal_c, _ = corners(*[np.asarray(x, np.float64) for x in goal])
    t = (np.arange(13) + 0.5) / 13
    tx, ty, tz = (g.ravel() for g in np.meshgrid(t, t, t, indexing="ij"))
    tt = np.stack([tx, ty, tz], -1)  # (2197, 3) in [0, 1]
    weights = np.prod(np.where(signs[None] > 0, tt[:, None], 1.0 - tt[:, None]), -1)  # (2197, 8)
    points = weights @ cur_c
    hull = ConvexHull(goal_c)
    inside = np.all(points @ hull.equations[:, :3].T + hull.equations[:, 3] <= 1e-3, axis=1)
    vol_a, vol_b = ConvexHull(cur_c).volume, hull.volume
    inter = vol_a * inside.mean()
    return inter / (vol_a + vol_b - inter), int(inside.sum()), vol_a, vol_b


vectors = st.lists(st.floats(-0.6, 0.6), min_size=3, max_size=3).map(np.array)
halves = st.lists(st.floats(0.05, 0.8), min_size=3, max_size=3).map(np.array)


@settings(max_examples=60, deadline=None)
@given(vectors, rotations, halves, vectors, rotations, halves)
def test_sampled_iou_matches_numpy_reference(ca, ra, ha, cb, rb, hb):
    cur, goal = (ca, ra, ha), (cb, rb, hb)
    ref, count, vol_a, vol_b = numpy_sampled_iou(cur, goal)
    got = float(_iou(*[np.asarray(x, np.float32) for x in cur + goal]))
    # float32 may flip a sample lying within ~1e-6 m of a face: allow one sample of slack.
    frac = got * (vol_a + vol_b) / (vol_a * (1.0 + got))
    assert abs(frac * 13**3 - count) <= 1.01
    if abs(frac * 13**3 - count) < 0.5:
        assert got == pytest.approx(ref, abs=1e-5)


# ---------------------------------------------------------------- rooms and vmap


def make_state(n, centers, rots, open_, missing, valid, pickupable, has_openness):
    return {
        "center": np.asarray(centers, np.float32),
        "rotation": np.asarray(rots, np.float32),
        "half_extents": np.tile(np.array([0.2, 0.1, 0.15], np.float32), (n, 1)),
        "openness": np.asarray(open_, np.float32),
        "pickupable": np.asarray(pickupable),
        "has_openness": np.asarray(has_openness),
        "missing": np.asarray(missing),
        "valid": np.asarray(valid),
    }


def test_compute_metrics_vmap_over_rooms_matches_single_rooms():
    n, rng = 4, np.random.default_rng(0)
    pick = [True, True, False, True]
    has_open = [False, False, True, False]
    rooms = []
    for r in range(3):
        centers = rng.uniform(-2, 2, (n, 3))
        rots = Rotation.random(n, random_state=r).as_matrix()
        valid = [True, True, True, r != 1]
        goal = make_state(n, centers, rots, [0, 0, 0.5, 0], [False] * n, valid, pick, has_open)
        start_c = centers + np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 2.0, 0]])
        start = make_state(n, start_c, rots, [0, 0, 0.9, 0], [False] * n, valid, pick, has_open)
        end_c = centers + np.array([[0.0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 2.0, 0]]) * r
        end_missing = [False, r == 2, False, False]
        end = make_state(
            n, end_c, rots, [0, 0, 0.5 + 0.1 * r, 0], end_missing, valid, pick, has_open
        )
        rooms.append((goal, start, end))
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *rooms)
    batched = jax.jit(jax.vmap(metrics.compute_metrics))(*stacked)
    for r, room in enumerate(rooms):
        single = metrics.compute_metrics(*room)
        for key, value in single.items():
            np.testing.assert_allclose(batched[key][r], value, atol=1e-6, err_msg=key)
    # Room 0: everything restored; room 1: slot 3 invalid, nothing left; room 2: object 3
    # 4 m from its goal (energy 1 by corner distance) and object 1 missing (newly misplaced).
    np.testing.assert_array_equal(batched["success"], [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(batched["num_initially_misplaced"], [3, 2, 3])
    np.testing.assert_array_equal(batched["num_newly_misplaced"], [0, 0, 1])
    np.testing.assert_array_equal(batched["fixed_strict"], [1.0, 1.0, 0.0])
    assert batched["end_energy"][2, 1] == 1.0 and batched["end_energy"][2, 3] > 0.5
