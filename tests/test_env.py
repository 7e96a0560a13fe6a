"""The step function: navigation, interactions, two phases, bad actions, one trace."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from env_helpers import CFG, functions, energy as _energy, task as _task, view_of as _view_of
from envs import actions as A
from envs import env as E
from envs import template as tp
from envs import truth


@pytest.fixture(scope="module")
def fns():
    return functions()


def test_reset_two_phases_and_observation(roomr_small, fns):
    arrays, _ = roomr_small
    reset, _, _ = fns
    walk, unsh = E.two_phase(CFG, _task(arrays, 0))
    np.testing.assert_array_equal(np.asarray(walk.obs.pose), np.asarray(unsh.obs.pose))
    assert _energy(walk).sum() == 0 and _energy(unsh).sum() > 0
    view = walk.obs
    assert isinstance(view, E.Observation) and isinstance(walk.sim, E.SimFrame)
    assert view.rgb.dtype == jnp.uint8 and view.depth.shape == (24, 24)
    assert walk.sim.geom_id.shape == (24, 24)
    d = np.asarray(view.depth)
    assert np.all(np.isfinite(d)) and np.all(d > 0)


def _footprint_samples(xpos, xmat, size, spacing=0.01):
    """Dense points of an upright box's footprint: a grid over its two horizontal axes."""
    vert = int(np.argmax(np.abs(xmat[2])))
    (i, j) = [k for k in range(3) if k != vert]
    u = np.linspace(-size[i], size[i], max(2, int(np.ceil(2 * size[i] / spacing)) + 1))
    v = np.linspace(-size[j], size[j], max(2, int(np.ceil(2 * size[j] / spacing)) + 1))
    uu, vv = np.meshgrid(u, v, indexing="ij")
    return (xpos[:2] + uu.reshape(-1, 1) * xmat[:2, i] + vv.reshape(-1, 1) * xmat[:2, j])


def test_the_agent_is_blocked_by_footprints_not_bounding_boxes(roomr_small):
    # Reference: the distance from the disc's centre to dense samples of each blocker's
    # footprint (upright boxes: every wall, furniture piece, openable and resting object
    # here), against `_blocked` on a 5 cm grid; a tilted box would block with its AABB.
    from scipy.spatial import cKDTree

    arrays, _ = roomr_small
    st = E._static("roomr")
    blocked = jax.jit(jax.vmap(lambda s, xy: E._blocked(CFG, s, xy), in_axes=(None, 0)))
    rotated = 0
    for row in (0, 1, 51):
        s = E.reset(CFG, _task(arrays, row), E.UNSHUFFLE, observe_now=False)
        f = s.task.fields
        xpos, xmat = (np.asarray(a) for a in E.kinematics(CFG, f, s.qpos))
        g = st["blockers"]
        lay = st["lay"]
        n_static = len(lay.walls) + len(lay.boxes) + lay.num_openables
        live = np.asarray(f["geom_rgba"])[g, 3] > 0
        live[n_static:] = np.asarray(f["obj_valid"])
        size = np.asarray(f["geom_size"])[g]
        pts = []
        for k in np.flatnonzero(live):
            m = xmat[g[k]]
            assert np.abs(m[2]).max() > 0.9998, "a tilted blocker: extend the reference"
            half_z = np.abs(m[2]) @ size[k]
            if xpos[g[k], 2] + half_z > E.BAND[0] and xpos[g[k], 2] - half_z < E.BAND[1]:
                pts.append(_footprint_samples(xpos[g[k]], m, size[k]))
                # a horizontal axis off the world's x and y by more than 3 degrees
                rotated += bool(np.min(np.abs(m[:2, np.abs(m[2]) < 0.5]), 0).max() > 0.05)
        tree = cKDTree(np.concatenate(pts))
        lo, hi = xpos[g[live], :2].min(0), xpos[g[live], :2].max(0)
        grid = np.stack(np.meshgrid(np.arange(lo[0], hi[0], 0.05),
                                    np.arange(lo[1], hi[1], 0.05), indexing="ij"), -1)
        xy = grid.reshape(-1, 2)
        dist, _ = tree.query(xy)
        got = np.asarray(blocked(s, jnp.asarray(xy, jnp.float32)))
        clear = np.abs(dist - E.AGENT_RADIUS) > 0.01  # the samples are 1 cm apart
        np.testing.assert_array_equal(got[clear], dist[clear] < E.AGENT_RADIUS)
        assert got.any() and (~got).any()
    assert rotated > 0  # some boxes stand at an angle: their AABB is not their footprint


def test_navigation_and_bad_actions(roomr_small, fns):
    arrays, _ = roomr_small
    reset, step, _ = fns
    s = reset(_task(arrays, 2), E.UNSHUFFLE)
    z = jnp.zeros(3)
    s1 = step(s, A.ROTATE_LEFT, z)
    assert int(s1.heading) == (int(s.heading) + 1) % 4 and bool(s1.obs.action_success)
    # walk until a wall stops the agent: the failed move reports failure and does not move
    cur = s1
    for _ in range(60):
        nxt = step(cur, A.MOVE_AHEAD, z)
        if not bool(nxt.obs.action_success):
            np.testing.assert_array_equal(np.asarray(nxt.xy), np.asarray(cur.xy))
            break
        assert np.abs(np.linalg.norm(np.asarray(nxt.xy - cur.xy)) - 0.25) < 1e-5
        cur = nxt
    else:
        raise AssertionError("never hit anything in 60 moves")
    up = step(step(s, A.LOOK_UP, z), A.LOOK_UP, z)  # +30 is the limit
    assert int(up.pitch) == 1 and not bool(up.obs.action_success)
    for bad in (-1, 9, 1000):
        b = step(s, bad, z)
        assert not bool(b.obs.action_success)
        np.testing.assert_array_equal(np.asarray(b.qpos), np.asarray(s.qpos))
        assert int(b.heading) == int(s.heading)
    d = step(s, A.DONE, z)
    assert bool(d.done)
    after = step(d, A.ROTATE_LEFT, z)
    assert int(after.heading) == int(d.heading) and not bool(after.obs.action_success)


def test_pickup_and_snap_drop_fix_a_moved_object(roomr_small, fns):
    arrays, _ = roomr_small
    reset, step, observe = fns
    lay = tp.template_model("roomr")[1]
    row = 0  # episode 0 of a scene: one object moved
    i = int(np.flatnonzero(arrays["moved"][row])[0])
    s = reset(_task(arrays, row), E.UNSHUFFLE)
    geom_obj = np.full(tp.template_model("roomr")[0].ngeom, -1)
    for k, parts in enumerate(lay.obj_parts):
        geom_obj[parts] = k
    now, _ = truth.object_poses(lay, s.qpos)
    goal, _ = truth.object_poses(lay, s.task.goal_qpos)
    e0 = _energy(s)
    assert e0[i] > 0
    # walkthrough: interactions always fail
    w = _view_of(reset(_task(arrays, row), E.WALKTHROUGH), observe, np.asarray(goal[i]),
                 geom_obj, i)
    assert not bool(step(w, A.PICKUP, goal[i]).obs.action_success)
    v = _view_of(s, observe, np.asarray(now[i]), geom_obj, i)
    far = step(v, A.PICKUP, now[i] + jnp.array([0.0, 0.0, 3.0]))
    assert not bool(far.obs.action_success)  # the point is not near the object
    p = step(v, A.PICKUP, now[i])
    assert bool(p.obs.action_success) and bool(p.obs.holding) and int(p.held) == i
    # a navigation-only step (the walkthrough's and the retrace's) refuses the same pickup and
    # turns as the full step does (the same integers and poses; the two programs' derived
    # float arrays may differ in the last bit: 1.5e-8 in one geom position with XLA's older
    # CPU emitters, the suite's)
    nav_step = jax.jit(functools.partial(E.step, CFG, interactions=False))
    with pytest.raises(ValueError, match="needs an observed state"):
        nav_step(v.replace(obs=None, sim=None), A.ROTATE_LEFT, now[i])
    n = nav_step(v, A.PICKUP, now[i])
    assert not bool(n.obs.action_success) and int(n.held) == -1
    np.testing.assert_array_equal(np.asarray(n.qpos), np.asarray(v.qpos))
    for a, b in zip(jax.tree.leaves(nav_step(v, A.ROTATE_LEFT, now[i])),
                    jax.tree.leaves(step(v, A.ROTATE_LEFT, now[i]))):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
        else:
            np.testing.assert_array_equal(a, b)
    # held: scored at its pose in the hand (test_rules checks that pose)
    assert 0.0 < _energy(p)[i] and not bool(E.final_metric_states(CFG, p)["missing"][i])
    # a pose from which the goal place is visible: find it with the object shown at its goal
    adr = jnp.asarray(lay.obj_qpos[i]) + jnp.arange(7)
    probe = p.replace(qpos=p.qpos.at[adr].set(p.task.goal_qpos[adr]))
    seen = _view_of(probe, observe, np.asarray(goal[i]), geom_obj, i)
    q = observe(p.replace(xy=seen.xy, heading=seen.heading, pitch=seen.pitch))
    dropped = step(q, A.DROP, goal[i])
    assert bool(dropped.obs.action_success) and not bool(dropped.obs.holding)
    e1 = _energy(dropped)
    assert e1[i] == 0.0
    assert np.all(e1[np.arange(len(e1)) != i] <= e0[np.arange(len(e0)) != i] + 1e-6)


def test_open_close_fixes_an_openness_change(roomr_small, fns):
    arrays, _ = roomr_small
    reset, step, observe = fns
    lay = tp.template_model("roomr")[1]
    row = 1  # odd episode: one openness change
    k = int(np.flatnonzero(arrays["open_changed"][row])[0])
    s = reset(_task(arrays, row), E.UNSHUFFLE)
    xpos, xmat = E.kinematics(CFG, s.task.fields, s.qpos)
    g = int(lay.openable_geoms[k])
    geom_open = np.full(tp.template_model("roomr")[0].ngeom, -1)
    geom_open[lay.openable_geoms] = np.arange(lay.num_openables)
    v = _view_of(s, observe, np.asarray(xpos[g]), geom_open, k)
    e0 = _energy(s)
    assert e0[lay.cap.objects + k] == 1.0
    o = step(v, A.OPEN_CLOSE, xpos[g])
    assert bool(o.obs.action_success)
    assert _energy(o)[lay.cap.objects + k] == 0.0
    back = step(observe(o), A.OPEN_CLOSE, xpos[g])  # toggles back to the shuffled openness
    assert _energy(back)[lay.cap.objects + k] == 1.0


def test_one_trace_for_a_batch(roomr_small):
    arrays, _ = roomr_small
    reset, step = E.batched(CFG)
    t1 = E.tasks_from_dataset(arrays, [0, 3])
    t2 = E.tasks_from_dataset(arrays, [55, 97])
    s1 = reset(t1, jnp.ones(2, jnp.int32))
    before = step._cache_size()
    a = step(s1, jnp.array([A.MOVE_AHEAD, 42]), jnp.zeros((2, 3)))
    b = step(reset(t2, jnp.ones(2, jnp.int32)), jnp.array([A.ROTATE_LEFT, A.DONE]),
             jnp.zeros((2, 3)))
    assert step._cache_size() - before == 1
    assert not bool(a.obs.action_success[1]) and bool(b.done[1])
    assert np.all(np.isfinite(np.asarray(b.obs.depth)))


def test_pallas_frame_search_gives_the_same_observations(roomr_small):
    """EnvConfig.render_kernel='pallas' (the culled kernel; interpret mode here) observes what
    the default scan observes, step for step."""
    import dataclasses

    from envs.observe import render_capacity

    arrays, _ = roomr_small
    cap = render_capacity("roomr", arrays["geom_rgba"])
    tasks = E.tasks_from_dataset(arrays, [1, 56])
    acts = [jnp.array([A.ROTATE_LEFT, A.MOVE_AHEAD]), jnp.array([A.LOOK_DOWN, A.ROTATE_RIGHT])]
    obs = []
    for kernel in ("scan", "pallas"):
        reset, step = E.batched(dataclasses.replace(CFG, render_capacity=cap,
                                                    render_kernel=kernel))
        s = reset(tasks, jnp.ones(2, jnp.int32))
        seen = [(s.obs, s.sim)]
        for a in acts:
            s = step(s, a, jnp.zeros((2, 3)))
            seen.append((s.obs, s.sim))
        obs.append(seen)
    for (scan, scan_sim), (kernel, kernel_sim) in zip(*obs):
        for key in ("rgb", "depth", "pose"):
            np.testing.assert_array_equal(np.asarray(getattr(kernel, key)),
                                          np.asarray(getattr(scan, key)))
        np.testing.assert_array_equal(np.asarray(kernel_sim.geom_id), np.asarray(scan_sim.geom_id))
    assert len({np.asarray(sim.geom_id).tobytes() for _, sim in obs[0]}) == 3  # the view changed
