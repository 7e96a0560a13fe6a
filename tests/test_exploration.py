"""Exploration policies (closer-aligned, coverage, retrace) on the fake box rooms.

Everything runs as a few compiled programs: ``lax.scan`` over steps of a vmap over rooms (and
over ``epsilon_d``), shared by the tests through module fixtures.
"""

import functools
import math

import fake_env as F
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from xla_helpers import xla_optimised

from cavr_jax import actions as A
from cavr_jax import exploration as X
from cavr_jax import retrace as R
from cavr_jax.geometry import Intrinsics, depth_to_world
from cavr_jax.mapping import MapConfig
from cavr_jax.planning import LatticeConfig

HW = 16
CFG = X.ExploreConfig(
    map=MapConfig(cell_size=0.125, shape=(56, 56), origin=(-0.3125, -0.3125)),
    lattice=LatticeConfig(stride=2, offset=0, agent_radius=0.2, cell_size=0.125),
    intr=Intrinsics(HW, HW, 90.0, 20.0),
    budget=150,
    retrace_budget=200,
    num_iters=8,
)
N_ROOMS = 16
EPS = (1.0, 1.5, 3.0)
TRACES = []


def rollout(room, pose, key, eps, coverage):
    """One room's walkthrough: final env and agent, actions (T,), seen cells per step (T,),
    and the candidate waypoints left at the end."""
    TRACES.append(coverage)
    env, ag = F.reset(room, pose, HW), X.init_agent_state(CFG, key)
    params = X.ExploreParams(eps)
    policy = X.coverage_step if coverage else X.explore_step

    def body(carry, _):
        env, ag = carry
        ag, a = policy(ag, F.obs(env), params, CFG)
        seen = jnp.sum(jnp.isfinite(ag.map.observation_distance))
        return (F.step(room, env, a, HW), ag), (a, seen)

    (env, ag), (acts, seen) = jax.lax.scan(body, (env, ag), None, length=CFG.budget + 1)
    return env, ag, acts, seen, X.pending_targets(ag, params, CFG)


def stack(trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@pytest.fixture(scope="module")
def rooms():
    rng = np.random.default_rng(7)
    made = [F.make_room(rng) for _ in range(N_ROOMS)]
    return stack([m[0] for m in made]), jnp.stack([jnp.asarray(m[1]) for m in made])


@pytest.fixture(scope="module")
def car(rooms):
    room, pose = rooms
    keys = jax.random.split(jax.random.PRNGKey(0), N_ROOMS)
    inner = jax.vmap(functools.partial(rollout, coverage=False), (0, 0, 0, None))
    run = jax.jit(jax.vmap(inner, (None, None, None, 0)))
    TRACES.clear()
    # 16 rooms x 3 values x 151 steps: 22 s with XLA's optimisations, 48 s without
    with xla_optimised():
        out = jax.block_until_ready(run(room, pose, keys, jnp.asarray(EPS, jnp.float32)))
    return out, len(TRACES)


@pytest.fixture(scope="module")
def cov(rooms):
    """Coverage on the rooms, plus room 0 again with its key and with another key."""
    room, pose = rooms
    keys = jax.random.split(jax.random.PRNGKey(0), N_ROOMS)
    keys = jnp.concatenate([keys, keys[:1], jax.random.PRNGKey(99)[None]])
    pick = jnp.asarray(list(range(N_ROOMS)) + [0, 0])
    room = jax.tree.map(lambda x: x[pick], room)
    run = jax.jit(jax.vmap(functools.partial(rollout, coverage=True), (0, 0, 0, None)))
    return jax.block_until_ready(run(room, pose[pick], keys, jnp.float32(1.5)))


@functools.partial(jax.jit, static_argnums=1)
def block_stats(maps, depth):
    """``X.block_stats`` over leading batch axes: (min m_o, floor, obstacle), each (..., Lx, Ly)."""
    fn = functools.partial(X.block_stats, cfg=CFG)
    for _ in range(depth):
        fn = jax.vmap(fn)
    return fn(maps)


def room_blocks(room, i):
    """(Lx, Ly) bool lattice blocks inside room i's floor."""
    w, d = float(room.boxes[i, 1, 0]), float(room.boxes[i, 3, 1])  # east wall x0, north y0
    a = np.arange(CFG.lat_shape[0]) * 0.25 - 0.25
    return (a[:, None] > 0) & (a[:, None] < w) & (a[None, :] > 0) & (a[None, :] < d)


def small_within(env, room, dist=1.5):
    seen, small = np.asarray(env.seen), np.asarray(room.small)
    return np.array([(seen[i][small[i]] <= dist).mean() for i in range(seen.shape[0])])


def test_action_ids_match_conventions_and_simulator():
    from envs import actions as env_actions

    names = ("MOVE_AHEAD", "ROTATE_LEFT", "ROTATE_RIGHT", "LOOK_UP", "LOOK_DOWN", "PICKUP")
    names += ("DROP", "OPEN_CLOSE", "DONE", "NUM_ACTIONS")
    assert [getattr(A, n) for n in names] == list(range(10))
    assert all(getattr(A, n) == getattr(env_actions, n) for n in names)


def test_fake_env_agrees_with_geometry():
    """Independently written ray model: back-projected wall hits lie on the wall plane."""
    room, _ = F.make_room(np.random.default_rng(0), size=(4.0, 3.0), n_furn=0, n_small=0)
    pose = jnp.asarray([2.0, 1.5, F.CAM_Z, 0.0, -math.pi / 6], jnp.float32)
    depth, hid, _, _ = jax.jit(F.render, static_argnums=2)(room, pose, HW)
    pts = np.asarray(depth_to_world(depth, pose, CFG.intr))
    wall = np.asarray(hid) == 1  # east wall, x = 4
    assert wall.sum() > 20 and (np.asarray(hid) == -1).sum() > 20
    np.testing.assert_allclose(pts[wall][:, 0], 4.0, atol=1e-4)
    np.testing.assert_allclose(pts[np.asarray(hid) == -1][:, 2], 0.0, atol=1e-4)


def test_one_program_over_rooms_of_different_sizes_and_eps(rooms, car):
    (_, ag, acts, seen, _), n_traces = car
    room, _ = rooms
    sizes = {(float(room.boxes[i, 1, 0]), float(room.boxes[i, 3, 1])) for i in range(N_ROOMS)}
    assert len(sizes) >= 8
    assert n_traces == 1  # three epsilon_d values x 16 rooms: one traced, compiled program
    assert acts.shape == (len(EPS), N_ROOMS, CFG.budget + 1)
    assert set(np.unique(np.asarray(acts))) <= {0, 1, 2, 3, 4, A.DONE}
    seen = np.asarray(seen)
    assert (np.diff(seen, axis=-1) >= 0).all()  # maps only fill in
    assert (seen[..., -1] > 5 * seen[..., 0]).all()
    floor = np.asarray(block_stats(ag.map, 2)[1])
    for i in range(N_ROOMS):  # most of the room's floor got mapped
        assert floor[1, i][room_blocks(room, i)].mean() > 0.6


def test_stops_when_nothing_above_eps(rooms, car):
    (_, ag, acts, _, pending), _ = car
    acts = np.asarray(acts)[2]  # epsilon_d = 3 m: finishes well inside the budget
    first_done = np.argmax(acts == A.DONE, axis=-1)
    assert (first_done < CFG.budget).all()
    assert all((acts[i, first_done[i] :] == A.DONE).all() for i in range(N_ROOMS))
    ag3 = jax.tree.map(lambda x: x[2], ag)
    assert (np.asarray(pending)[2] == 0).all()
    room, _ = rooms
    m_o_all = np.asarray(block_stats(ag3.map, 1)[0])
    for i in range(N_ROOMS):  # seen room blocks are almost all within epsilon_d
        m_o = m_o_all[i]
        inside = room_blocks(room, i) & np.isfinite(m_o)
        assert (m_o[inside] <= 3.0).mean() > 0.9


def test_smaller_eps_more_steps_lower_distance(rooms, car):
    (_, ag, acts, _, _), _ = car
    room, _ = rooms
    steps = (np.asarray(acts) != A.DONE).sum(-1).mean(-1)  # per epsilon_d
    mean_mo = np.zeros((len(EPS), N_ROOMS))
    m_o = np.asarray(block_stats(ag.map, 2)[0])
    for e in range(len(EPS)):
        for i in range(N_ROOMS):
            mean_mo[e, i] = np.minimum(m_o[e, i][room_blocks(room, i)], 5.0).mean()
    print("steps per eps", dict(zip(EPS, steps)), "mean m_o", dict(zip(EPS, mean_mo.mean(-1))))
    assert steps[0] >= steps[1] > steps[2]
    assert mean_mo.mean(-1)[0] < mean_mo.mean(-1)[1] < mean_mo.mean(-1)[2]


def test_closer_aligned_beats_coverage(rooms, car, cov):
    room, _ = rooms
    (env, _, acts, _, _), _ = car
    c_env, _, c_acts, _, _ = cov
    car_frac = small_within(jax.tree.map(lambda x: x[1], env), room)
    cov_frac = small_within(jax.tree.map(lambda x: x[:N_ROOMS], c_env), room)
    diff = car_frac - cov_frac
    t = diff.mean() / (diff.std(ddof=1) / math.sqrt(N_ROOMS))
    car_steps = (np.asarray(acts)[1] != A.DONE).sum(-1).mean()
    cov_steps = (np.asarray(c_acts)[:N_ROOMS] != A.DONE).sum(-1).mean()
    small = np.asarray(room.small)
    car_obj = (np.asarray(env.seen)[1] <= 1.5)[small]
    cov_obj = (np.asarray(c_env.seen)[:N_ROOMS] <= 1.5)[small]
    only_car, only_cov = int((car_obj & ~cov_obj).sum()), int((cov_obj & ~car_obj).sum())
    p_sign = sum(
        math.comb(only_car + only_cov, k) for k in range(only_car, only_car + only_cov + 1)
    )
    p_sign /= 2 ** (only_car + only_cov)  # one-sided sign test on the discordant objects
    print(
        f"small boxes within 1.5 m: CAR {car_frac.mean():.3f} ({car_steps:.0f} steps), "
        f"coverage {cov_frac.mean():.3f} ({cov_steps:.0f} steps), paired t over rooms {t:.2f}, "
        f"objects only CAR {only_car} / only coverage {only_cov} (sign test p {p_sign:.1e})"
    )
    assert diff.mean() > 0.05 and t > 2.0 and p_sign < 0.01


def test_coverage_is_seeded(cov):
    traj = np.asarray(cov[1].traj)
    np.testing.assert_array_equal(traj[N_ROOMS], traj[0])  # same key, same walk
    assert not np.array_equal(traj[N_ROOMS + 1], traj[0])


def _lattice_key(p):
    return (
        round(p[0] / 0.25),
        round(p[1] / 0.25),
        round(p[3] / (math.pi / 2)) % 4,
        round(p[4] / (math.pi / 6)),
    )


def test_retrace_aligns_and_skips_blocked_pose(rooms, car):
    room, pose = rooms
    (_, ag, _, _, _), _ = car
    n_r = 3
    walk = jax.tree.map(lambda x: x[1, :n_r], ag)  # epsilon_d = 1.5 walkthroughs
    traj, n = np.asarray(walk.traj), np.asarray(walk.traj_len)
    blocked_frame, rooms_u = [], []
    for i in range(n_r):  # a new 0.2 m box on a mid-walk position
        keys = [_lattice_key(p) for p in traj[i, : n[i]]]
        moves = [t for t in range(1, n[i]) if keys[t][:2] != keys[t - 1][:2]]
        t = moves[len(moves) // 2]
        x, y = traj[i, t, :2]
        blocked_frame.append([s for s in range(n[i]) if keys[s][:2] == keys[t][:2]])
        rooms_u.append(
            F.add_box(take(room, i), F.N_SLOTS - 1, (x - 0.1, y - 0.1, 0.0, x + 0.1, y + 0.1, 0.5))
        )
    rooms_u = stack([take(room, i) for i in range(n_r)] + rooms_u)
    idx = jnp.asarray(list(range(n_r)) * 2)
    walk2 = jax.tree.map(lambda x: x[idx], walk)

    def one(ag, room_u, p):
        env, ag = F.reset(room_u, p, HW), R.start_retrace(ag, CFG)

        def body(carry, _):
            env, ag = carry
            ag, a = R.retrace_step(ag, F.obs(env), CFG)
            return (F.step(room_u, env, a, HW), ag), (a, env.pose)

        (_, ag), out = jax.lax.scan(body, (env, ag), None, length=CFG.retrace_budget + 1)
        return ag, out

    ag_u, (acts_u, poses_u) = jax.jit(jax.vmap(one))(walk2, rooms_u, pose[idx])
    align, acts_u, poses_u = np.asarray(ag_u.align), np.asarray(acts_u), np.asarray(poses_u)
    for r in range(2 * n_r):
        i = r % n_r
        al = align[r][align[r] >= 0]
        assert (np.diff(al) > 0).all() and (acts_u[r] == A.DONE).any()
        for u in np.nonzero(align[r] >= 0)[0]:  # aligned frames have the recorded camera pose
            assert _lattice_key(poses_u[r, u]) == _lattice_key(traj[i, align[r, u]])
        keys = [_lattice_key(p) for p in traj[i, : n[i]]]
        distinct = {t for t in range(n[i]) if t == 0 or keys[t] != keys[t - 1]}
        if r < n_r:  # unchanged room: every pose revisited, in about the walkthrough's steps
            assert distinct <= set(al.tolist())
            assert (acts_u[r] != A.DONE).sum() <= n[i] + 5
        else:  # the blocked pose is skipped, the rest mostly retraced
            assert not set(blocked_frame[i]) & set(al.tolist())
            assert al.max() > max(blocked_frame[i])
            assert len(set(al.tolist()) & distinct) > 0.8 * len(distinct)


def test_memory_formula_matches_pytree():
    for cfg in (CFG, X.ExploreConfig()):
        state = X.init_agent_state(cfg, jax.random.PRNGKey(0))
        nbytes = sum(leaf.nbytes for leaf in jax.tree.leaves(state))
        assert X.state_memory_bytes(cfg) == nbytes
    n_x, n_y = CFG.map.shape
    assert X.state_memory_bytes(CFG) == 6 * n_x * n_y + 2 * 28 * 28 + 20 * 151 + 4 * 201 + 62
