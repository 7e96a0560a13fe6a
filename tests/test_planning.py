"""cavr_jax.planning against heapq Dijkstra over the same (position, heading) state graph."""

import functools
import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax import mapping as M
from cavr_jax import planning as P

DIRS = [(1, 0), (0, 1), (-1, 0), (0, -1)]  # heading 0: +x, 1: +y, 2: -x, 3: -y
SHAPE = (13, 11)
N_ITERS = 60


def ref_successors(free, a, b, h):
    """(action, next state) pairs: move only into a free in-lattice cell; rotations always."""
    out = [(P.ROTATE_LEFT, (a, b, (h + 1) % 4)), (P.ROTATE_RIGHT, (a, b, (h + 3) % 4))]
    na, nb = a + DIRS[h][0], b + DIRS[h][1]
    if 0 <= na < free.shape[0] and 0 <= nb < free.shape[1] and free[na, nb]:
        out.append((P.MOVE_AHEAD, (na, nb, h)))
    return out


def ref_dijkstra(free, goal):
    """Multi-source Dijkstra from the goal states over reversed edges (all costs 1)."""
    return ref_dijkstra_weighted(free, np.where(goal, 0.0, P.UNREACHABLE), np.ones(free.shape))


def random_layout(rng, shape, density):
    free = rng.random(shape) > density
    goal = np.zeros(shape + (4,), bool)
    for _ in range(rng.integers(1, 4)):
        a, b = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        if rng.random() < 0.5:
            goal[a, b, :] = True
        else:
            goal[a, b, rng.integers(0, 4)] = True
    return free, goal


dist_batched = jax.jit(jax.vmap(P.distance_to_goals, in_axes=(0, 0, None)), static_argnums=2)
dist_single = jax.jit(P.distance_to_goals, static_argnums=2)
next_action = jax.jit(P.next_action)
is_converged = jax.jit(P.is_converged)
bellman_round = jax.jit(P.bellman_round)


def assert_matches(got, ref):
    reach = np.isfinite(ref)
    np.testing.assert_array_equal(got < P.UNREACHABLE, reach)
    np.testing.assert_array_equal(got[reach], ref[reach])
    np.testing.assert_array_equal(got[~reach], np.float32(P.UNREACHABLE))


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    layouts = [random_layout(rng, SHAPE, d) for d in (0.1, 0.2, 0.3, 0.3, 0.4, 0.25)]
    free = np.stack([f for f, _ in layouts])
    goal = np.stack([g for _, g in layouts])
    dist = np.asarray(dist_batched(jnp.asarray(free), jnp.asarray(goal), N_ITERS))
    return free, goal, dist


def test_distance_matches_dijkstra_batched(batch):
    free, goal, dist = batch
    assert dist.dtype == np.float32 and dist.shape == (6,) + SHAPE + (4,)
    n_unreach = 0
    for b in range(len(free)):
        ref = ref_dijkstra(free[b], goal[b])
        assert_matches(dist[b], ref)
        assert bool(is_converged(jnp.asarray(dist[b]), jnp.asarray(free[b])))
        n_unreach += int(np.isinf(ref).sum())
    assert n_unreach > 0 and dist[dist < P.UNREACHABLE].max() > 15  # non-trivial cases


def _min_plus(left, right):
    a_l, c_l = left
    a_r, c_r = right
    return jnp.minimum(a_r, c_r + a_l), jnp.minimum(c_r + c_l, P.UNREACHABLE)


def _round_of_four_scans(dist, free, enter=None):
    """One Bellman round with its straight-run sweep as four separate scans (one a heading)."""
    left, right, back = (jnp.roll(dist, k, axis=-1) for k in (-1, 1, 2))
    dist = jnp.minimum(jnp.minimum(dist, 1.0 + jnp.minimum(left, right)), 2.0 + back)
    cost = jnp.where(free, 1.0 if enter is None else enter, P.UNREACHABLE).astype(jnp.float32)
    big = jnp.float32(P.UNREACHABLE)
    nxt_x = jnp.pad(cost[1:, :], ((0, 1), (0, 0)), constant_values=big)
    prv_x = jnp.pad(cost[:-1, :], ((1, 0), (0, 0)), constant_values=big)
    nxt_y = jnp.pad(cost[:, 1:], ((0, 0), (0, 1)), constant_values=big)
    prv_y = jnp.pad(cost[:, :-1], ((0, 0), (1, 0)), constant_values=big)
    out = []
    for h, (c, axis, rev) in enumerate(((nxt_x, 0, True), (nxt_y, 1, True), (prv_x, 0, False),
                                        (prv_y, 1, False))):
        out.append(jax.lax.associative_scan(_min_plus, (dist[..., h], c), reverse=rev,
                                            axis=axis)[0])
    return jnp.minimum(jnp.stack(out, -1), P.UNREACHABLE)


@pytest.mark.parametrize("shape", [(12, 12), (13, 11)])
def test_shared_scans_equal_four_scans_and_dijkstra(shape):
    # the sweep shares its scans between headings (one scan on a square lattice, two on
    # another): bit for bit the four separate scans', and the distances Dijkstra's
    rng = np.random.default_rng(3)
    free, goal = random_layout(rng, shape, 0.25)
    free_j, d0 = jnp.asarray(free), jnp.asarray(np.where(goal, 0.0, P.UNREACHABLE), jnp.float32)
    enter = jnp.asarray(np.where(rng.random(shape) < 0.3, 3.0, 1.0), jnp.float32)
    for e in (None, enter):
        d = d0
        for _ in range(4):  # a few rounds, so that the inputs are not only 0 and UNREACHABLE
            want = np.asarray(_round_of_four_scans(d, free_j, e))
            d = P.bellman_round(d, free_j, e)
            np.testing.assert_array_equal(np.asarray(d), want)
    got = np.asarray(dist_single(free_j, jnp.asarray(goal), N_ITERS))
    assert_matches(got, ref_dijkstra(free, goal))


def test_greedy_reaches_goal_in_exactly_dist_steps(batch):
    free, goal, dist = batch
    rng = np.random.default_rng(1)
    for b in range(len(free)):
        reachable = np.argwhere((dist[b] > 0) & (dist[b] < P.UNREACHABLE))
        for k in rng.choice(len(reachable), size=min(6, len(reachable)), replace=False):
            a, bb, h = (int(v) for v in reachable[k])
            steps, target = 0, int(dist[b, a, bb, h])
            while True:
                act = int(next_action(dist[b], free[b], jnp.array([a, bb]), h))
                if act == P.NO_ACTION:
                    break
                succ = dict(ref_successors(free[b], a, bb, h))
                assert act in succ, "greedy chose a move into a blocked cell"
                a, bb, h = succ[act]
                steps += 1
                assert steps <= target
            assert steps == target and goal[b, a, bb, h]


def ref_dijkstra_weighted(free, goal_cost, enter):
    """Dijkstra from priced goal states over reversed edges: a move into cell c costs
    enter[c], a turn 1."""
    lx, ly = free.shape
    preds = {}
    for a in range(lx):
        for b in range(ly):
            for h in range(4):
                for act, s2 in ref_successors(free, a, b, h):
                    w = float(enter[s2[0], s2[1]]) if act == P.MOVE_AHEAD else 1.0
                    preds.setdefault(s2, []).append(((a, b, h), w))
    dist = np.full((lx, ly, 4), np.inf)
    heap = []
    for s in np.argwhere(goal_cost < P.UNREACHABLE):
        s = tuple(int(v) for v in s)
        dist[s] = float(goal_cost[s])
        heap.append((dist[s], s))
    heapq.heapify(heap)
    while heap:
        d, s = heapq.heappop(heap)
        if d > dist[s]:
            continue
        for p, w in preds.get(s, []):
            if d + w < dist[p]:
                dist[p] = d + w
                heapq.heappush(heap, (d + w, p))
    return dist


def test_entry_costs_and_goal_prices_match_weighted_dijkstra():
    # the executor's planner: goal states priced (0, 12, 50) and cells entered at 1 or 3
    rng = np.random.default_rng(7)
    run = jax.jit(P.distance_from_costs, static_argnums=2)
    for density in (0.15, 0.3):
        free, goal = random_layout(rng, SHAPE, density)
        price = np.where(goal, rng.choice([0.0, 12.0, 50.0], goal.shape), P.UNREACHABLE)
        enter = np.where(rng.random(SHAPE) < 0.3, 3.0, 1.0).astype(np.float32)
        got = np.asarray(run(jnp.asarray(free), jnp.asarray(price, jnp.float32), N_ITERS,
                             jnp.asarray(enter)))
        assert_matches(got, ref_dijkstra_weighted(free, price, enter))
        # the greedy walk spends exactly the cost-to-go (moves at their entry cost), stopping
        # where the goal state's own price is the cost-to-go (as the executor does)
        reach = np.argwhere((got > 0) & (got < P.UNREACHABLE))
        for k in rng.choice(len(reach), size=min(8, len(reach)), replace=False):
            a, b, h = (int(v) for v in reach[k])
            spent, want = 0.0, float(got[a, b, h])
            while price[a, b, h] > got[a, b, h]:
                act = int(next_action(got, free, jnp.array([a, b]), h, jnp.asarray(enter)))
                assert act != P.NO_ACTION
                a, b, h = dict(ref_successors(free, a, b, h))[act]
                spent += float(enter[a, b]) if act == P.MOVE_AHEAD else 1.0
                assert spent <= want
            assert spent + float(price[a, b, h]) == want
    # without entry costs: the unit-cost planner, bitwise
    free, goal = random_layout(rng, SHAPE, 0.2)
    unit = np.asarray(run(jnp.asarray(free), jnp.where(goal, 0.0, P.UNREACHABLE), N_ITERS,
                          jnp.ones(SHAPE, jnp.float32)))
    np.testing.assert_array_equal(unit, np.asarray(dist_single(jnp.asarray(free),
                                                               jnp.asarray(goal), N_ITERS)))


def test_position_goal_mask_any_heading():
    rng = np.random.default_rng(2)
    free, _ = random_layout(rng, SHAPE, 0.25)
    goal2 = np.zeros(SHAPE, bool)
    goal2[3, 4] = goal2[10, 9] = True
    got = np.asarray(dist_single(free, goal2, N_ITERS))
    assert_matches(got, ref_dijkstra(free, np.repeat(goal2[..., None], 4, -1)))


def test_few_iterations_are_upper_bounds_and_converge():
    # a serpentine corridor needs one straight run per leg
    free = np.zeros(SHAPE, bool)
    free[:, ::2] = True
    for k, row in enumerate(range(1, SHAPE[1], 2)):
        free[SHAPE[0] - 1 if k % 2 == 0 else 0, row] = True
    goal = np.zeros(SHAPE + (4,), bool)
    goal[0, 0, 2] = True
    ref = ref_dijkstra(free, goal)
    truth = np.where(np.isinf(ref), P.UNREACHABLE, ref).astype(np.float32)
    d = np.where(goal, 0.0, P.UNREACHABLE).astype(np.float32)
    for _ in range(7):
        nxt = np.asarray(bellman_round(d, free))
        assert (nxt >= truth).all() and (nxt <= d).all()  # monotone, never below the truth
        d = nxt
    assert not (d == truth).all() and not bool(is_converged(jnp.asarray(d), jnp.asarray(free)))
    assert_matches(np.asarray(dist_single(free, goal, N_ITERS)), ref)


def ref_lattice_free(obst, cfg):
    k = math.floor(cfg.agent_radius / cfg.cell_size + 1e-6)
    lx = (obst.shape[0] - 1 - cfg.offset) // cfg.stride + 1
    ly = (obst.shape[1] - 1 - cfg.offset) // cfg.stride + 1
    out = np.ones((lx, ly), bool)
    for a in range(lx):
        for b in range(ly):
            ci, cj = cfg.offset + cfg.stride * a, cfg.offset + cfg.stride * b
            for di in range(-k, k + 1):
                for dj in range(-k, k + 1):
                    if math.hypot(di, dj) * cfg.cell_size > cfg.agent_radius + 1e-6:
                        continue
                    i, j = ci + di, cj + dj
                    inside = 0 <= i < obst.shape[0] and 0 <= j < obst.shape[1]
                    if obst[i, j] if inside else cfg.border_blocked:
                        out[a, b] = False
    return out


@pytest.mark.parametrize("offset,border", [(0, True), (2, False), (3, True)])
def test_lattice_free_matches_reference(offset, border):
    cfg = P.LatticeConfig(offset=offset, border_blocked=border)
    rng = np.random.default_rng(offset)
    obst = rng.random((43, 37)) < 0.01
    got = np.asarray(jax.jit(P.lattice_free_from_obstacles, static_argnums=1)(obst, cfg))
    ref = ref_lattice_free(obst, cfg)
    assert got.shape == P.lattice_shape(obst.shape, cfg) == ref.shape
    np.testing.assert_array_equal(got, ref)
    assert 0 < ref.sum() < ref.size
    # footprint: radius 4 cells, centre criterion
    kern = P.footprint_kernel(cfg)
    assert kern.shape == (9, 9) and kern[4, 0] and not kern[1, 1] and kern.sum() == 49


def test_next_action_tie_break_and_stops():
    free = np.ones((5, 5), bool)
    goal = np.zeros((5, 5, 4), bool)
    goal[2, 2, 0] = True
    d = np.asarray(dist_single(free, goal, N_ITERS))
    pos = jnp.array([2, 2])
    assert int(next_action(d, free, pos, 0)) == P.NO_ACTION  # at the goal
    assert int(next_action(d, free, pos, 2)) == P.ROTATE_LEFT  # left/right tie -> left
    assert int(next_action(d, free, pos, 3)) == P.ROTATE_LEFT  # -y -> +x is a left turn
    assert int(next_action(d, free, pos, 1)) == P.ROTATE_RIGHT
    assert int(next_action(d, free, jnp.array([0, 2]), 0)) == P.MOVE_AHEAD
    # move vs rotate ties: goals one move ahead and one left/right turn away -> move first
    goal2 = np.zeros((5, 5, 4), bool)
    goal2[2, 1, 0] = goal2[1, 1, 1] = goal2[1, 1, 3] = True
    d2 = np.asarray(dist_single(free, goal2, N_ITERS))
    assert d2[1, 1, 0] == 1.0
    assert int(next_action(d2, free, jnp.array([1, 1]), 0)) == P.MOVE_AHEAD
    goal2[2, 1, 0] = False
    d2 = np.asarray(dist_single(free, goal2, N_ITERS))
    assert int(next_action(d2, free, jnp.array([1, 1]), 0)) == P.ROTATE_LEFT
    walled = free.copy()
    walled[:, 3] = False  # goal row cut off
    goal3 = np.zeros((5, 5), bool)
    goal3[0, 4] = True
    d3 = np.asarray(dist_single(walled, goal3[..., None].repeat(4, -1), N_ITERS))
    assert d3[0, 0, 0] == P.UNREACHABLE
    assert int(next_action(d3, walled, jnp.array([0, 0]), 0)) == P.NO_ACTION


def test_step_and_mark_blocked_never_wrap():
    free = np.ones((4, 3), bool)
    free[2, 1] = False
    step = jax.jit(P.step_lattice)
    pos, h, blocked = step(free, jnp.array([1, 1]), 0, P.MOVE_AHEAD)
    assert list(np.asarray(pos)) == [1, 1] and int(h) == 0 and bool(blocked)
    pos, h, blocked = step(free, jnp.array([1, 1]), 1, P.MOVE_AHEAD)
    assert list(np.asarray(pos)) == [1, 2] and not bool(blocked)
    assert int(step(free, jnp.array([1, 1]), 3, P.ROTATE_LEFT)[1]) == 0
    assert int(step(free, jnp.array([1, 1]), 0, P.ROTATE_RIGHT)[1]) == 3
    pos, _, blocked = step(free, jnp.array([0, 0]), 2, P.MOVE_AHEAD)  # off the edge
    assert list(np.asarray(pos)) == [0, 0] and bool(blocked)
    mark = jax.jit(P.mark_blocked)
    out = np.asarray(mark(free, jnp.array([0, 1]), 0))
    expect = free.copy()
    expect[1, 1] = False
    np.testing.assert_array_equal(out, expect)
    for pos, h in (([0, 0], 2), ([0, 0], 3), ([3, 2], 0), ([3, 2], 1)):  # facing outside
        np.testing.assert_array_equal(np.asarray(mark(free, jnp.array(pos), h)), free)


def test_conversions():
    mcfg = M.MapConfig(shape=(60, 55), origin=(-1.0, 2.0))
    lcfg = P.LatticeConfig(offset=2)
    idx = jnp.array([[0, 0], [3, 4], [11, 10]])
    xy = P.lattice_to_world(idx, mcfg, lcfg)
    np.testing.assert_allclose(
        np.asarray(xy), np.array([-1.0, 2.0]) + (2 + 5 * np.asarray(idx) + 0.5) * 0.05, atol=1e-5
    )
    np.testing.assert_array_equal(np.asarray(P.world_to_lattice(xy + 0.1, mcfg, lcfg)), idx)
    yaws = jnp.array([0.0, math.pi / 2, math.pi, -math.pi / 2, 2 * math.pi - 0.01, 0.7])
    np.testing.assert_array_equal(np.asarray(P.yaw_to_heading(yaws)), [0, 1, 2, 3, 0, 0])


@functools.partial(jax.jit, static_argnums=(4,))
def plan_rooms(obstacle, goal, pos, heading, cfg):
    """Map -> free lattice -> cost-to-go -> action, vmapped over rooms in one program."""

    def one(obst, g, p, h):
        free = P.lattice_free_from_obstacles(obst, cfg)
        dist = P.distance_to_goals(free, g, N_ITERS)
        return free, dist, P.next_action(dist, free, p, h)

    return jax.vmap(one)(obstacle, goal, pos, heading)


def test_vmap_rooms_map_to_action():
    cfg = P.LatticeConfig()
    rng = np.random.default_rng(3)
    n, shape = 4, (60, 55)
    lshape = P.lattice_shape(shape, cfg)
    obst = np.zeros((n,) + shape, bool)
    obst[:, [0, -1], :] = True
    obst[:, :, [0, -1]] = True
    obst[0, 30, 15:] = True  # room 0: a long wall, a gap at low y
    obst[3, 30, 5:] = True  # room 3: the gap is too narrow for the agent: no path
    obst[1, 20:40, 25] = True  # room 1: a short wall
    obst[2] |= rng.random(shape) < 0.004  # room 2: clutter
    goal = np.zeros((n,) + lshape, bool)
    goal[:, 9, 8] = True
    pos = np.array([[2, 2], [2, 3], [3, 2], [2, 2]], np.int32)
    heading = np.array([0, 1, 3, 0], np.int32)
    free, dist, act = (np.asarray(v) for v in plan_rooms(obst, goal, pos, heading, cfg))
    for r in range(n):
        ref_free = ref_lattice_free(obst[r], cfg)
        np.testing.assert_array_equal(free[r], ref_free)
        ref = ref_dijkstra(ref_free, np.repeat(goal[r][..., None], 4, -1))
        assert_matches(dist[r], ref)
        a, b, h = int(pos[r, 0]), int(pos[r, 1]), int(heading[r])
        if r == 3:
            assert np.isinf(ref[a, b, h]) and int(act[r]) == P.NO_ACTION
            continue
        succ = dict(ref_successors(ref_free, a, b, h))
        assert int(act[r]) in succ and ref[succ[int(act[r])]] == ref[a, b, h] - 1
    assert len({float(dist[r, 2, 2, 0]) for r in range(n)}) > 1  # layouts really differ
