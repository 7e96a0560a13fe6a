"""RoomR 2023's interaction rules in the step (`envs.interaction`, docs/CONVENTIONS.md):
the open/close toggle, the fall from the hand, the snap's visibility, the held object's
score, breakage, and the settle that lets a dropped object knock another one."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from env_helpers import CFG, functions, LAYOUT, energy, slot_map, task, view_of
from envs import actions as A
from envs import env as E
from envs import interaction as rules
from envs import metrics as mt
from envs import truth
from envs.objects import FAMILY_NAMES

LAY = LAYOUT


SETTLE = jax.jit(functools.partial(E.settle_state, CFG, steps=300))  # 1.5 s of physics


@pytest.fixture(scope="module")
def fns():
    return functions()


def _obj_pos(state, i):
    return np.asarray(truth.object_poses(LAY, state.qpos)[0][i])


def _holding(state, i):
    """`state` with object `i` in the hand (as a PICKUP leaves it), observed again."""
    adr = LAY.obj_qpos[i] + np.arange(7)
    park = np.concatenate([rules.park_positions("roomr")[i],
                           np.asarray(rules.held_quat(state.heading))])
    return state.replace(qpos=state.qpos.at[adr].set(jnp.asarray(park)), held=jnp.int32(i))


def test_open_close_on_an_unchanged_openable_makes_it_newly_misplaced(roomr_small, fns):
    arrays, _ = roomr_small
    reset, step, observe = fns
    rows = [r for r in range(len(arrays["episode_id"]))
            if (arrays["open_valid"][arrays["scene_index"][r]].astype(bool)
                & ~arrays["open_changed"][r].astype(bool)).any()]
    row = rows[0]
    s = reset(task(arrays, row), E.UNSHUFFLE)
    k = int(np.flatnonzero(arrays["open_valid"][arrays["scene_index"][row]].astype(bool)
                           & ~arrays["open_changed"][row].astype(bool))[0])
    xpos, _ = E.kinematics(CFG, s.task.fields, s.qpos)
    centre = xpos[int(LAY.openable_geoms[k])]
    v = view_of(s, observe, np.asarray(centre), slot_map("open"), k)
    slot = LAY.cap.objects + k
    assert energy(v)[slot] == 0.0
    o = step(v, A.OPEN_CLOSE, centre)
    assert bool(o.obs.action_success)
    qmax = float(arrays["open_qmax"][arrays["scene_index"][row]][k])
    openness = float(o.qpos[LAY.openable_qpos[k]]) / qmax
    assert openness == pytest.approx(float(arrays["open_toggle"][row][k]), abs=1e-5)
    assert abs(openness - float(s.qpos[LAY.openable_qpos[k]]) / qmax) > 0.2
    assert energy(o)[slot] == 1.0
    g = truth.metric_state(LAY, s.task.fields, s.task.goal_qpos)
    m = mt.compute_metrics(g, E.final_metric_states(CFG, s), E.final_metric_states(CFG, o))
    assert int(m["num_newly_misplaced"]) == 1 and float(m["fixed_strict"]) == 0.0
    xpos, _ = E.kinematics(CFG, o.task.fields, o.qpos)  # where the opened part is now
    back = step(observe(o), A.OPEN_CLOSE, xpos[int(LAY.openable_geoms[k])])
    assert bool(back.obs.action_success)  # the toggle's other state: the start
    assert energy(back)[slot] == 0.0


def _far_moved(arrays):
    adr = LAY.obj_qpos[:, None] + np.arange(3)
    return [(r, int(i)) for r in range(20) for i in np.flatnonzero(arrays["moved"][r])
            if np.linalg.norm(arrays["start_qpos"][r][adr[i]]
                              - arrays["goal_qpos"][arrays["scene_index"][r]][adr[i]]) > 1.0]


def _far_moved_in_view(arrays, fns):
    """(unshuffle start state, slot, its centre, a state viewing it) of the first object moved
    more than 1 m."""
    reset, _, observe = fns
    row, i = _far_moved(arrays)[0]
    s = reset(task(arrays, row), E.UNSHUFFLE)
    now = _obj_pos(s, i)
    return s, i, now, view_of(s, observe, now, slot_map("obj"), i)


def test_a_drop_away_from_the_goal_falls_from_the_hand_and_rests_under_physics(roomr_small,
                                                                              fns):
    arrays, _ = roomr_small
    reset, step, observe = fns
    s, i, now, v = _far_moved_in_view(arrays, fns)
    p = observe(step(v, A.PICKUP, jnp.asarray(now)))
    assert int(p.held) == i
    hand = np.asarray(E.hand_pose(CFG, p))
    # point where the object was (far from its goal): no snap, so no "put it at the point"
    d = step(p, A.DROP, jnp.asarray(now))
    assert not bool(d.obs.action_success)  # RoomR: a drop that does not snap fails ...
    assert not bool(d.obs.holding) and int(d.held) == -1  # ... and empties the hand
    after = _obj_pos(d, i)
    np.testing.assert_allclose(after[:2], hand[:2], atol=1e-5)  # straight down from the hand
    assert after[2] < hand[2] and np.linalg.norm(after - now) > 0.1
    # it came to rest: the settle (MJX physics, every object free) keeps it there; a settle
    # that does not end at rest and valid would leave the state unchanged, so check the
    # rest of the room moved a little too (the physics ran)
    settled = SETTLE(d)
    np.testing.assert_allclose(_obj_pos(settled, i), after, atol=0.03)
    assert not np.array_equal(np.asarray(settled.qpos), np.asarray(d.qpos))


def test_no_snap_with_the_goal_out_of_frame_or_beyond_reach(roomr_small, fns):
    arrays, _ = roomr_small
    reset, step, observe = fns
    s, i, now, v = _far_moved_in_view(arrays, fns)
    p = observe(step(v, A.PICKUP, jnp.asarray(now)))
    goal = np.asarray(truth.object_poses(LAY, s.task.goal_qpos)[0][i])
    adr = jnp.asarray(LAY.obj_qpos[i]) + jnp.arange(7)
    probe = p.replace(qpos=p.qpos.at[adr].set(p.task.goal_qpos[adr]))
    seen = view_of(probe, observe, goal, slot_map("obj"), i)
    at = observe(p.replace(xy=seen.xy, heading=seen.heading, pitch=seen.pitch))
    assert energy(step(at, A.DROP, jnp.asarray(goal)))[i] == 0.0  # the control: it snaps
    # the same place, turned away: the goal is not in the frame
    away = observe(at.replace(heading=(at.heading + 2) % 4, pitch=jnp.int32(0)))
    yaw = float(away.obs.pose[3])
    assert (goal[:2] - np.asarray(away.obs.pose[:2])) @ [np.cos(yaw), np.sin(yaw)] < 0  # behind
    d = step(away, A.DROP, jnp.asarray(goal))
    assert not bool(d.obs.action_success) and energy(d)[i] > 0
    # farther than 1.5 m from the agent's axis, facing it with the goal in frame
    far = None
    for r in np.arange(1.6, 3.0, 0.25):
        for ang in np.linspace(0, 2 * np.pi, 16, endpoint=False):
            xy = np.round((goal[:2] + r * np.array([np.cos(ang), np.sin(ang)])) / 0.25) * 0.25
            dist = np.linalg.norm(goal[:2] - xy)
            if dist <= 1.55 or E._blocked(CFG, p, jnp.asarray(xy, jnp.float32)):
                continue
            to = goal - np.array([xy[0], xy[1], 1.5])
            h = int(np.round(np.arctan2(to[1], to[0]) / (np.pi / 2))) % 4
            yaw = h * np.pi / 2
            fwd = np.array([np.cos(yaw), np.sin(yaw)])
            along = to[:2] @ fwd
            side = abs(to[0] * fwd[1] - to[1] * fwd[0])
            if along > 0 and side < along * 0.9:  # inside the 90 degree frame sideways
                pitch = int(np.clip(np.round(np.arctan2(to[2], along) / (np.pi / 6)), -2, 1))
                far = observe(p.replace(xy=jnp.asarray(xy, jnp.float32), heading=jnp.int32(h),
                                        pitch=jnp.int32(pitch)))
                break
        if far is not None:
            break
    assert far is not None
    pose = np.asarray(far.obs.pose)
    assert np.linalg.norm(goal[:2] - pose[:2]) > 1.5
    d = step(far, A.DROP, jnp.asarray(goal))
    assert not bool(d.obs.action_success) and energy(d)[i] > 0


def test_an_object_held_at_the_end_is_scored_at_its_hand_pose(roomr_small, fns):
    arrays, _ = roomr_small
    reset, step, observe = fns
    s, i, now, v = _far_moved_in_view(arrays, fns)
    p = step(v, A.PICKUP, jnp.asarray(now))
    st = E.final_metric_states(CFG, p)
    centre, rot = np.asarray(st["center"][i]), np.asarray(st["rotation"][i])
    # AI2-THOR's hand: 0.38 m along the optical axis and 0.16 m down the camera frame (or
    # pulled back towards the camera on that line when something is in the way)
    pose = np.asarray(p.obs.pose)
    yaw, pitch = pose[3], pose[4]
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    up = np.array([-np.sin(pitch) * np.cos(yaw), -np.sin(pitch) * np.sin(yaw), np.cos(pitch)])
    nominal = pose[:3] + 0.38 * fwd - 0.16 * up
    off = centre - pose[:3]
    u = (nominal - pose[:3]) / np.linalg.norm(nominal - pose[:3])
    assert np.linalg.norm(np.cross(off, u)) < 1e-4 and 0 <= off @ u <= np.linalg.norm(
        nominal - pose[:3]) + 1e-5
    # turned to the agent's rotation, as AI2-THOR turns an object it picks up
    np.testing.assert_allclose(rot, [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0],
                                     [0, 0, 1]], atol=1e-5)
    assert not bool(st["missing"][i])
    goal = truth.metric_state(LAY, s.task.fields, s.task.goal_qpos)
    want = mt.object_energy(goal["center"][i], goal["rotation"][i], goal["half_extents"][i],
                            centre, rot, goal["half_extents"][i], 0.0, 0.0, True, False, False)
    assert energy(p)[i] == pytest.approx(float(want), abs=1e-6)


def test_breaks_by_impulse_hand_computed():
    breakable = jnp.asarray(rules.breakable_families())
    mug, book = FAMILY_NAMES.index("mug"), FAMILY_NAMES.index("book")
    # 1 kg falling 1 m lands at sqrt(2 g) = 4.43 m/s: 4.43 N s > 3.6; 0.5 kg: 2.21 N s
    assert bool(rules.breaks(mug, 1.0, 1.0, breakable))
    assert not bool(rules.breaks(mug, 0.5, 1.0, breakable))
    assert not bool(rules.breaks(book, 5.0, 1.0, breakable))  # not a breakable type
    # the threshold: m sqrt(2 g h) = 3.6 at h = 3.6^2 / (2 g m^2)
    h = 3.6 ** 2 / (2 * 9.81 * 1.0)
    assert bool(rules.breaks(mug, 1.0, h * 1.01, breakable))
    assert not bool(rules.breaks(mug, 1.0, h * 0.99, breakable))


def test_a_breakable_object_dropped_hard_breaks(roomr_small, fns):
    arrays, _ = roomr_small
    reset, step, observe = fns
    s = reset(task(arrays, 0), E.UNSHUFFLE)
    i = int(np.flatnonzero(arrays["obj_valid"][arrays["scene_index"][0]])[0])
    body = int(LAY.obj_bodies[i])
    mug = FAMILY_NAMES.index("mug")
    f = dict(s.task.fields)
    f["obj_family"] = f["obj_family"].at[i].set(mug)
    f["body_mass"] = f["body_mass"].at[body].set(5.0)
    s = s.replace(task=s.task.replace(fields=f))
    held = observe(_holding(s, i))
    hand = np.asarray(E.hand_pose(CFG, held))
    d = step(held, A.DROP, jnp.zeros(3) + 50.0)  # nowhere near its goal: it falls
    fall = hand[2] - _obj_pos(d, i)[2]  # upright, so its centre falls as far as its bottom
    assert fall > 0.05  # 5 kg from 5 cm: 5 sqrt(2 g 0.05) = 4.95 N s > 3.6
    assert bool(d.broken[i]) and energy(d)[i] == 1.0
    pick = step(observe(d), A.PICKUP, jnp.asarray(_obj_pos(d, i)))
    assert int(pick.held) != i  # broken pieces are not picked up
    # the same fall of a 50 g mug, and of a 5 kg book, breaks nothing
    light = dict(f, body_mass=f["body_mass"].at[body].set(0.05))
    book = dict(f, obj_family=f["obj_family"].at[i].set(FAMILY_NAMES.index("book")))
    for fields in (light, book):
        other = s.replace(task=s.task.replace(fields=fields))
        d2 = step(observe(_holding(other, i)), A.DROP, jnp.zeros(3) + 50.0)
        assert not bool(d2.broken[i])
        assert not bool(E.final_metric_states(CFG, d2)["missing"][i])


def _tables(state):
    """(centre, half size) in world axes of the room's visible furniture boxes whose top is a
    table's (0.4-0.95 m high, at least 0.5 m x 0.4 m)."""
    xpos, xmat = E.kinematics(CFG, state.task.fields, state.qpos)
    sizes = np.einsum("gij,gj->gi", np.abs(np.asarray(xmat)),
                      np.asarray(state.task.fields["geom_size"]))
    rgba = np.asarray(state.task.fields["geom_rgba"])
    return [(np.asarray(xpos[g]), sizes[g]) for g in LAY.boxes
            if rgba[g, 3] > 0 and 0.4 < xpos[g][2] + sizes[g][2] < 0.95
            and sizes[g][0] > 0.25 and sizes[g][1] > 0.2]


def _edge_scene(s, observe, c, h, side, b, a):
    """`s` with B at the table's `side` edge (0..3: +x, +y, -x, -y), its centre 0.15 of its
    half width inside it (0.3 was marginal: a last-bit change in XLA's code flipped the tip), A (heavier) in the hand of an agent facing the edge whose hand is
    over B's overhanging half; None when something is in the hand's way."""
    half = np.asarray(s.task.fields["obj_half"])
    axis, sign = side % 2, 1.0 if side < 2 else -1.0
    hb = half[b]
    edge = c[axis] + sign * h[axis]
    top = c[2] + h[2]
    qb = np.array([c[0], c[1], top + hb[2] + 0.001, 1, 0, 0, 0])
    qb[axis] = edge - sign * 0.15 * hb[axis]
    q = s.qpos.at[LAY.obj_qpos[b] + np.arange(7)].set(jnp.asarray(qb, jnp.float32))
    hand = qb[:2].copy()
    hand[axis] = edge + sign * 0.5 * hb[axis]
    agent = hand.copy()
    agent[axis] += sign * 0.38
    heading = (side + 2) % 4  # facing back towards the table
    f = dict(s.task.fields)
    f["body_mass"] = f["body_mass"].at[int(LAY.obj_bodies[a])].set(1.0)
    f["body_mass"] = f["body_mass"].at[int(LAY.obj_bodies[b])].set(0.2)
    f["obj_family"] = f["obj_family"].at[a].set(FAMILY_NAMES.index("book"))  # unbreakable
    base = s.replace(qpos=q, xy=jnp.asarray(agent, jnp.float32), heading=jnp.int32(heading),
                     pitch=jnp.int32(0), stage=jnp.int32(E.UNSHUFFLE),
                     task=s.task.replace(fields=f))
    held = observe(_holding(base, a))
    if np.linalg.norm(np.asarray(E.hand_pose(CFG, held))[:2] - hand) > 1e-3:
        return None
    return observe(base), held, qb, top


def test_a_dropped_object_can_knock_another_off_a_surface(roomr_small, fns):
    """B sits at the edge of a table, A falls from the hand onto B's overhanging side: the
    settle (every untouched object free) tips B off the table. Without the drop B stays."""
    arrays, _ = roomr_small
    reset, step, observe = fns
    found = None
    for row in (0, 50):  # one episode of each scene
        s = reset(task(arrays, row), E.WALKTHROUGH)
        valid = np.flatnonzero(arrays["obj_valid"][arrays["scene_index"][row]])
        half = np.asarray(s.task.fields["obj_half"])
        pos = np.asarray(truth.object_poses(LAY, s.qpos)[0])
        small = [i for i in valid if half[i, 2] <= 0.1 and max(half[i, :2]) <= 0.12]
        for c, h in _tables(s):
            for side in range(4):
                axis, sign = side % 2, 1.0 if side < 2 else -1.0
                edge = c[:2].copy()
                edge[axis] += sign * h[axis]
                if not small or any(np.linalg.norm(pos[j, :2] - edge) < 0.5 for j in valid):
                    continue
                b = small[0]
                a = max((j for j in valid if j != b and half[j, 2] < 0.15),
                        key=lambda j: np.prod(half[j]))
                found = _edge_scene(s, observe, c, h, side, b, a)
                if found:
                    break
            if found:
                break
        if found:
            break
    assert found is not None
    base, held, qb, top = found
    alone = SETTLE(base)  # without the drop B stays on the table
    assert abs(_obj_pos(alone, b)[2] - qb[2]) < 0.01
    d = step(held, A.DROP, jnp.zeros(3) + 50.0)
    assert _obj_pos(d, a)[2] > qb[2]  # A came to rest on B
    knocked = SETTLE(d)
    assert _obj_pos(knocked, b)[2] < top - 0.1  # B fell off the table
