"""The executor's kernels against independent references: the view check against a frame of
known depth, sight lines on the height map against a dense NumPy walk, the height map and the
seen-from cells against loops; the goal order and chains; the outcome accounting."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax import executor as X
from cavr_jax.geometry import Intrinsics, depth_to_world
from cavr_jax.mapping import MapConfig
from cavr_jax.navigation import ExploreConfig
from cavr_jax.planning import UNREACHABLE, LatticeConfig

INTR = Intrinsics(16, 16)
MAP = MapConfig(shape=(64, 64), origin=(0.0, 0.0))
CFG = ExploreConfig(map=MAP, lattice=LatticeConfig(), intr=INTR)


def _pose(x, y, yaw, pitch, z=1.5):
    return jnp.array([x, y, z, yaw, pitch], jnp.float32)


def test_in_view_against_a_frame_of_known_depth():
    # every pixel sees a sphere of radius 2 m around the camera: a target on it is in view,
    # one beyond it is hidden, one nearer is in view; outside the frustum, never
    pose = _pose(1.0, 1.0, 0.3, -0.5)
    depth = jnp.full((16, 16), 2.0)
    pts = np.asarray(depth_to_world(depth, pose, INTR)).reshape(-1, 3)
    rng = np.random.default_rng(0)
    for p in pts[rng.choice(len(pts), 20, replace=False)]:
        d = p - np.asarray(pose[:3])
        assert bool(X.in_view(depth, pose, jnp.asarray(p), 0.05, INTR))
        assert not bool(X.in_view(depth, pose, jnp.asarray(p + 0.5 * d / 2.0), 0.2, INTR))
        assert bool(X.in_view(depth, pose, jnp.asarray(p - 0.5 * d / 2.0), 0.0, INTR))
    # behind the camera, and level with it 90 deg to the side
    back = np.asarray(pose[:3]) - 1.0 * np.array([math.cos(0.3), math.sin(0.3), 0.0])
    assert not bool(X.in_view(depth, pose, jnp.asarray(back), 5.0, INTR))
    side = np.asarray(pose[:3]) + np.array([math.cos(0.3 + 1.57), math.sin(0.3 + 1.57), 0.0])
    assert not bool(X.in_view(depth, pose, jnp.asarray(side), 5.0, INTR))
    # an occluder on one of the four pixels around the projection hides the target
    target = jnp.asarray(pts[8 * 16 + 8] * 0.999 + np.asarray(pose[:3]) * 0.001)
    assert bool(X.in_view(depth, pose, target, 0.05, INTR))
    assert not bool(X.in_view(depth.at[8, 8].set(1.0), pose, target, 0.05, INTR))


def _sight_reference(top, cam, target):
    """A dense walk (4,000 points) of the same rule as `line_of_sight`: (clear, length of
    the blocked stretch in metres)."""
    s = np.linspace(0.0, 1.0, 4000)
    v = target - cam
    pts = cam + s[:, None] * v
    r = (1.0 - s) * np.linalg.norm(v[:2])
    cell = np.floor(pts[:, :2] / MAP.cell_size).astype(int)
    inside = (cell >= 0).all(1) & (cell < 64).all(1)
    c = np.clip(cell, 0, 63)
    h = top[c[:, 0], c[:, 1]].astype(float) * X.TOP_UNIT
    counts = (r > X.SIGHT_STOP) | ((r > X.SIGHT_NEAR) & (h > target[2] + X.OWN_HEIGHT))
    blocked = inside & counts & (h > pts[:, 2] + X.SIGHT_MARGIN)
    return not np.any(blocked), blocked.sum() * np.linalg.norm(v) / (len(s) - 1)


def test_line_of_sight_against_a_dense_walk():
    rng = np.random.default_rng(1)
    top = np.zeros((64, 64), np.uint8)
    top[30, 5:60] = 125  # a wall one cell thick, 2.5 m high, along y at x = 1.5-1.55 m
    top[10:20, 40:50] = 38  # a table 0.76 m high
    top[45:47, 10:12] = 15  # a low box, 0.3 m
    cams, targets = [], []
    while len(cams) < 300:  # sight lines of the executor's band: at most 1.5 m across
        c = [rng.uniform(0.1, 3.1), rng.uniform(0.1, 3.1), 1.5]
        a, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.5)
        t = [c[0] + r * np.cos(a), c[1] + r * np.sin(a), rng.uniform(0.0, 1.4)]
        if 0.0 < t[0] < 3.2 and 0.0 < t[1] < 3.2:
            cams.append(c)
            targets.append(t)
    cams, targets = np.array(cams, np.float32), np.array(targets, np.float32)
    got = np.asarray(jax.vmap(lambda c, t: X.line_of_sight(jnp.asarray(top), c, t, MAP))(
        jnp.asarray(cams), jnp.asarray(targets)))
    ref = [_sight_reference(top, c, t) for c, t in zip(cams, targets)]
    clear = np.array([r[0] for r in ref])
    chord = np.array([r[1] for r in ref])
    assert clear.sum() > 30 and (~clear).sum() > 30
    # never blocked where the dense walk is clear; always blocked where it crosses an
    # obstacle for longer than the kernel's sample spacing (a thin wall crossed at any but a
    # grazing angle)
    assert np.all(got[clear])
    spacing = 1.6 * np.sqrt(2) / (X.SIGHT_SAMPLES - 1)
    assert (chord > spacing).sum() > 30 and not np.any(got[chord > spacing])
    assert np.mean(got == clear) > 0.98
    # the object's own cells (within SIGHT_STOP of the target) never block its sight line
    own = np.zeros((64, 64), np.uint8)
    own[38:42, 38:42] = 60
    assert bool(X.line_of_sight(jnp.asarray(own), jnp.array([0.5, 2.0, 1.5]),
                                jnp.array([2.0, 2.0, 0.8]), MAP))
    # but a table top over a target on the floor hides it from the table's side, not the other
    table = np.zeros((64, 64), np.uint8)
    table[30:40, 30:50] = 23  # 0.46 m, its edge at x = 2.0 m
    floor_target = jnp.array([1.97, 2.0, 0.08])
    assert not bool(X.line_of_sight(jnp.asarray(table), jnp.array([0.8, 2.0, 1.5]),
                                    floor_target, MAP))
    assert bool(X.line_of_sight(jnp.asarray(table), jnp.array([3.2, 2.0, 1.5]),
                                floor_target, MAP))


def test_height_map_against_a_loop():
    rng = np.random.default_rng(2)
    depth = jnp.asarray(rng.uniform(0.5, 3.0, (3, 16, 16)), jnp.float32)
    depth = depth.at[0, :4].set(INTR.max_range)  # misses are left out
    pose = jnp.stack([_pose(1.5, 1.5, a, p) for a, p in ((0.0, -0.5), (2.0, -1.0), (4.0, 0.0))])
    got = np.asarray(X.height_map(depth, pose, INTR, MAP))
    want = np.zeros((64, 64), np.uint8)
    for t in range(3):
        pts = np.asarray(depth_to_world(depth[t], pose[t], INTR)).reshape(-1, 3)
        for p, d in zip(pts, np.asarray(depth[t]).reshape(-1)):
            i, j = math.floor(p[0] / 0.05), math.floor(p[1] / 0.05)
            if d < INTR.max_range and p[2] > MAP.floor_margin and 0 <= i < 64 and 0 <= j < 64:
                want[i, j] = max(want[i, j], min(255, round(p[2] / X.TOP_UNIT)))
    assert want.max() > 0
    np.testing.assert_array_equal(got, want)


def test_seen_from_marks_the_cells_of_the_frames_that_show_the_target():
    target = jnp.array([2.0, 1.5, 0.5])
    poses, depths = [], []
    for x, y, yaw in ((1.0, 1.5, 0.0), (1.0, 1.5, math.pi), (0.5, 0.5, 0.6), (2.5, 2.5, 0.0)):
        poses.append(_pose(x, y, yaw, -0.5))
        depths.append(jnp.full((16, 16), 3.0))
    depths[2] = jnp.full((16, 16), 0.8)  # something near hides the target from there
    depths.append(jnp.zeros((16, 16)))  # an empty row of the memory
    poses.append(_pose(1.0, 1.5, 0.0, -0.5))
    got = np.asarray(X.seen_from(jnp.stack(depths), jnp.stack(poses), target, 0.2, CFG))
    want = np.zeros(CFG.lat_shape, bool)
    for d, p in zip(depths[:4], poses[:4]):
        if bool(X.in_view(d, p, target, 0.2, INTR)):
            want[round(float(p[0]) / 0.25 - 0.1), round(float(p[1]) / 0.25 - 0.1)] = True
    assert want.sum() == 1 and want[4, 6]  # only the first frame sees it
    np.testing.assert_array_equal(got, want)


def _state(pick, place, valid, outcome=None, attempts=None):
    ex = X.init_exec_state(jnp.asarray(pick, jnp.float32), jnp.asarray(place, jnp.float32),
                           jnp.asarray(valid), CFG)
    if outcome is not None:
        ex = ex._replace(outcome=jnp.asarray(outcome, jnp.int32))
    if attempts is not None:
        ex = ex._replace(attempts=jnp.asarray(attempts, jnp.int32))
    return ex


def test_goal_order_nearest_first_chains_and_retries():
    pick = [[3.0, 0.0, 0.5], [1.0, 0.0, 0.5], [2.0, 0.0, 0.5]]
    place = [[0.0, 3.0, 0.5], [0.0, 2.0, 0.5], [0.0, 1.0, 0.5]]
    xy = jnp.zeros(2)
    k, found = X.next_goal(_state(pick, place, [True] * 3), xy)
    assert bool(found) and int(k) == 1  # the nearest
    # goal 1's place is where goal 0's object is: goal 1 waits, goal 0 goes before it
    chained = [place[0], [3.0, 0.05, 0.5], place[2]]
    assert int(X.next_goal(_state(pick, chained, [True] * 3), xy)[0]) == 2
    ex = _state(pick, chained, [True] * 3, outcome=[X.PENDING, X.PENDING, X.PLACED])
    assert int(X.next_goal(ex, xy)[0]) == 0
    # done goals are skipped; one abandoned for want of budget comes back after the pending
    ex = _state(pick, place, [True] * 3, outcome=[X.BUDGET, X.PLACED, X.PENDING],
                attempts=[1, 1, 0])
    assert int(X.next_goal(ex, xy)[0]) == 2
    ex = ex._replace(outcome=jnp.array([X.BUDGET, X.PLACED, X.MISSED]))
    assert int(X.next_goal(ex, xy)[0]) == 0
    ex = ex._replace(attempts=jnp.array([X.MAX_ATTEMPTS, 1, 1]))
    assert not bool(X.next_goal(ex, xy)[1])  # nothing left: DONE


def test_report_counts_every_goal_once():
    outcome = [X.PLACED, X.OPENED, X.BUDGET, X.NOT_IN_VIEW, X.PENDING, X.PLACED]
    ex = _state(np.zeros((6, 3)), np.ones((6, 3)), [True] * 5 + [False], outcome=outcome)
    rep = {k: int(v) for k, v in X.report(ex).items()}
    assert set(rep) == set(X.REPORT_KEYS)
    assert rep["goals"] == 5 and rep["placed"] == 1 and rep["opened"] == 1
    assert rep["fail_budget"] == rep["fail_not_in_view"] == rep["fail_unfinished"] == 1
    assert rep["placed"] + rep["opened"] + sum(rep[k] for k in X.FAIL_KEYS) == rep["goals"]
    assert all(int(v) == 0 for v in X.empty_report().values())


@pytest.mark.parametrize("heading", [0, 1, 2, 3])
def test_approach_costs_band_facing_and_sight(heading):
    target = jnp.array([1.6, 1.6, 0.5])
    free = jnp.ones(CFG.lat_shape, bool)
    tried = jnp.zeros(CFG.lat_shape, bool)
    top = jnp.zeros(MAP.shape, jnp.uint8)
    seen = jnp.zeros(CFG.lat_shape, bool).at[6, 2].set(True)
    costs = np.asarray(X.approach_costs(target, free, tried, top, 1.5, seen, 1.5, CFG))
    for a in range(CFG.lat_shape[0]):
        for b in range(CFG.lat_shape[1]):
            xy = np.array([a, b]) * 0.25 + 0.025
            v = np.asarray(target[:2]) - xy
            d = np.linalg.norm(v)
            bearing = math.degrees(math.atan2(v[1], v[0])) - 90 * heading
            off = abs((bearing + 180) % 360 - 180)
            ok = X.NEAR <= d <= 1.5 and off <= X.FACING_DEG
            want = (0.0 if (a, b) == (6, 2) else X.SIGHT_COST) if ok else UNREACHABLE
            assert costs[a, b, heading] == pytest.approx(want), (a, b)
