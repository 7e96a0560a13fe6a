"""cavr_jax.mapping against a pixel-by-pixel float64 NumPy reference loop."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax import geometry as G
from cavr_jax import mapping as M

INTR = G.Intrinsics(width=32, height=32, fovy_deg=90.0, max_range=20.0)
CFG_H = M.MapConfig(shape=(80, 60), origin=(-2.0, -1.5), max_range=8.0, distance="horizontal")
CFG_3D = M.MapConfig(shape=(80, 60), origin=(-2.0, -1.5), max_range=8.0, distance="3d")


def ref_rays(pose, h=32, w=32, fovy=90.0):
    y, p = pose[3], pose[4]
    f = np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), math.sin(p)])
    r = np.array([math.sin(y), -math.cos(y), 0.0])
    rot = np.stack([r, np.cross(r, f), -f], axis=1)
    f_px = (h / 2) / math.tan(math.radians(fovy) / 2)
    jj, ii = np.meshgrid(np.arange(w) + 0.5 - w / 2, np.arange(h) + 0.5 - h / 2)
    d = np.stack([jj, -ii, np.full_like(jj, -f_px)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d @ rot.T


def ref_init(cfg):
    return [np.zeros(cfg.shape, bool), np.zeros(cfg.shape, bool), np.full(cfg.shape, np.inf)]


def ref_update(maps, depth, pose, cfg):
    """Loop over pixels: the map semantics written out once more, in float64."""
    obst, free, m_o = (m.copy() for m in maps)
    pts = pose[:3] + depth[..., None].astype(np.float64) * ref_rays(pose)
    rng_max = min(cfg.max_range, INTR.max_range)
    for i in range(depth.shape[0]):
        for j in range(depth.shape[1]):
            d = float(depth[i, j])
            if not (0.0 < d < rng_max):
                continue
            x, y, z = pts[i, j]
            ci = math.floor((x - cfg.origin[0]) / cfg.cell_size)
            cj = math.floor((y - cfg.origin[1]) / cfg.cell_size)
            if not (0 <= ci < cfg.shape[0] and 0 <= cj < cfg.shape[1]):
                continue
            dist = d if cfg.distance == "3d" else math.hypot(x - pose[0], y - pose[1])
            if z <= cfg.floor_margin:
                free[ci, cj] = True
            elif z <= cfg.agent_height:
                obst[ci, cj] = True
            if z <= cfg.observe_height:
                m_o[ci, cj] = min(m_o[ci, cj], dist)
    return [obst, free, m_o]


def sanitize(depth, pose, cfg, tol=2e-3):
    """Invalidate pixels within float32 noise of a cell edge or a height threshold."""
    pts = pose[:3] + depth[..., None].astype(np.float64) * ref_rays(pose)
    u = (pts[..., :2] - np.array(cfg.origin)) / cfg.cell_size
    near_edge = (np.abs(u - np.round(u)) < tol).any(-1)
    z = pts[..., 2]
    near_z = np.zeros_like(near_edge)
    for t in (cfg.floor_margin, cfg.agent_height, cfg.observe_height):
        near_z |= np.abs(z - t) < 1e-4
    near_range = np.abs(depth - cfg.max_range) < 1e-4
    out = depth.copy()
    out[near_edge | near_z | near_range] = INTR.max_range
    return out


def random_frames(rng, n, cfg):
    poses, depths = [], []
    for _ in range(n):
        pose = np.array(
            [
                rng.uniform(-1.8, 1.8),
                rng.uniform(-1.3, 1.3),
                1.5,
                rng.uniform(-np.pi, np.pi),
                math.radians(rng.choice([-60, -30, -30, 0, 30])),
            ]
        )
        depth = rng.uniform(0.2, 5.0, (32, 32))
        depth[rng.random((32, 32)) < 0.1] = INTR.max_range  # misses
        depth[rng.random((32, 32)) < 0.05] = rng.uniform(8.0, 19.0)  # beyond the map range
        rz = ref_rays(pose)[..., 2]
        t_floor = np.where(rz < 0, -pose[2] / np.minimum(rz, -1e-9), np.inf)
        on_floor = (rng.random((32, 32)) < 0.4) & (t_floor < 6.0)
        depth[on_floor] = t_floor[on_floor]  # floor returns
        poses.append(pose.astype(np.float32).astype(np.float64))
        depths.append(sanitize(depth.astype(np.float32), poses[-1], cfg))
    return np.stack(poses), np.stack(depths).astype(np.float32)


@functools.partial(jax.jit, static_argnums=(2,))
def run_rooms(depths, poses, cfg):
    """(B, T, H, W), (B, T, 5) -> per-room maps after T frames: vmap over rooms, scan time."""

    def one_room(d, p):
        def body(state, frame):
            return M.update_map(state, frame[0], frame[1], INTR, cfg), None

        return jax.lax.scan(body, M.init_map(cfg), (d, p))[0]

    return jax.vmap(one_room)(depths, poses)


@pytest.mark.parametrize("cfg", [CFG_H, CFG_3D], ids=["horizontal", "3d"])
def test_update_matches_reference_over_rooms_and_frames(cfg):
    rng = np.random.default_rng(0 if cfg is CFG_H else 1)
    n_rooms, n_frames = 2, 3
    frames = [random_frames(rng, n_frames, cfg) for _ in range(n_rooms)]
    poses = np.stack([f[0] for f in frames]).astype(np.float32)
    depths = np.stack([f[1] for f in frames])
    out = run_rooms(jnp.asarray(depths), jnp.asarray(poses), cfg)
    for b in range(n_rooms):
        ref = ref_init(cfg)
        for t in range(n_frames):
            ref = ref_update(ref, depths[b, t], poses[b, t].astype(np.float64), cfg)
        obst, free, m_o = (np.asarray(a[b]) for a in out)
        assert ref[0].sum() > 20 and ref[1].sum() > 5
        np.testing.assert_array_equal(obst, ref[0])
        np.testing.assert_array_equal(free, ref[1])
        np.testing.assert_array_equal(np.isfinite(m_o), np.isfinite(ref[2]))
        seen = np.isfinite(ref[2])
        if cfg.distance == "3d":  # m_o is a min over the input depths: exact
            np.testing.assert_array_equal(m_o[seen], ref[2][seen].astype(np.float32))
        else:
            np.testing.assert_allclose(m_o[seen], ref[2][seen], rtol=2e-6, atol=2e-6)
        state = M.MapState(*(jnp.asarray(a[b]) for a in out))
        for eps in (1.0, 2.5):
            assert int(M.count_seen(state, eps)) == int((ref[2] <= eps).sum())
        assert int(M.count_seen(state)) == int(seen.sum())
    # rooms differ, so the batch really carried two layouts
    assert not np.array_equal(np.asarray(out.obstacle[0]), np.asarray(out.obstacle[1]))


def test_accumulate_exact_scatter_min_max():
    """Same float32 points and distances in: bit-exact maps out (duplicates per cell)."""
    cfg = CFG_H
    rng = np.random.default_rng(7)
    n = 3000
    cells = rng.integers(-5, 30, (n, 2))  # some outside, many repeats per cell
    xy = np.array(cfg.origin) + (cells + 0.5 + rng.uniform(-0.4, 0.4, (n, 2))) * cfg.cell_size
    z = rng.choice([-0.02, 0.03, 0.5, 1.2, 1.9, 2.4], n) + rng.uniform(-0.005, 0.005, n)
    pts = np.concatenate([xy, z[:, None]], 1).astype(np.float32)
    dist = rng.uniform(0.1, 6.0, n).astype(np.float32)
    valid = rng.random(n) < 0.8
    init = M.init_map(cfg)
    got = jax.jit(M.accumulate_points, static_argnums=4)(
        init, jnp.asarray(pts), jnp.asarray(dist), jnp.asarray(valid), cfg
    )
    obst, free, m_o = ref_init(cfg)
    m_o = m_o.astype(np.float32)
    for k in range(n):
        i, j = cells[k]
        if not valid[k] or not (0 <= i < cfg.shape[0] and 0 <= j < cfg.shape[1]):
            continue
        if z[k] <= cfg.floor_margin:
            free[i, j] = True
        elif z[k] <= cfg.agent_height:
            obst[i, j] = True
        if z[k] <= cfg.observe_height:
            m_o[i, j] = min(m_o[i, j], dist[k])
    np.testing.assert_array_equal(np.asarray(got.obstacle), obst)
    np.testing.assert_array_equal(np.asarray(got.explored_free), free)
    np.testing.assert_array_equal(np.asarray(got.observation_distance), m_o)
    assert obst.sum() > 50 and free.sum() > 50


def test_out_of_grid_points_are_dropped_not_wrapped():
    cfg = CFG_H
    n_x, n_y = cfg.shape
    cs, (x0, y0) = cfg.cell_size, cfg.origin
    cells = np.array([[-1, 3], [n_x, 3], [3, -1], [3, n_y], [-1, -1], [n_x, n_y], [-41, 3]])
    xy = np.array([x0, y0]) + (cells + 0.5) * cs
    for zval in (0.0, 1.0):
        pts = np.concatenate([xy, np.full((len(cells), 1), zval)], 1)
        st = M.accumulate_points(
            M.init_map(cfg), jnp.asarray(pts), jnp.ones(len(cells)), jnp.ones(len(cells), bool), cfg
        )
        assert not np.asarray(st.obstacle).any() and not np.asarray(st.explored_free).any()
        assert np.isinf(np.asarray(st.observation_distance)).all()
    # and the edge cells themselves are reachable
    edge = np.array([[0, 0], [n_x - 1, n_y - 1]])
    pts = np.concatenate([np.array([x0, y0]) + (edge + 0.5) * cs, np.ones((2, 1))], 1)
    st = M.accumulate_points(M.init_map(cfg), jnp.asarray(pts), jnp.ones(2), jnp.ones(2, bool), cfg)
    assert np.asarray(st.obstacle)[0, 0] and np.asarray(st.obstacle)[-1, -1]
    assert np.asarray(st.obstacle).sum() == 2


def test_floor_frame_marks_only_floor():
    cfg = CFG_H
    pose = np.array([0.1, -0.2, 1.5, 0.8, math.radians(-60)])
    rays = ref_rays(pose)
    t = -pose[2] / rays[..., 2]
    depth = np.where(t > 0, t, INTR.max_range).astype(np.float32)
    st = jax.jit(M.update_map, static_argnums=(3, 4))(
        M.init_map(cfg), jnp.asarray(depth), jnp.asarray(pose, jnp.float32), INTR, cfg
    )
    assert not np.asarray(st.obstacle).any()
    free = np.asarray(st.explored_free)
    ref = ref_update(ref_init(cfg), sanitize(depth, pose, cfg, tol=0.0), pose, cfg)[1]
    assert free.sum() > 50
    # the floor points are on the floor, so seen cells are exactly the floor cells
    np.testing.assert_array_equal(free, np.isfinite(np.asarray(st.observation_distance)))
    # allow the (rare) pixel on a cell edge to fall either side
    assert (free != ref).sum() <= 2


def test_cells_world_roundtrip_and_memory():
    cfg = CFG_H
    cells = jnp.array([[0, 0], [3, 7], [79, 59], [-2, 5]])
    xy = M.cell_to_world(cells, cfg)
    np.testing.assert_allclose(
        np.asarray(xy), np.array(cfg.origin) + (np.asarray(cells) + 0.5) * 0.05, atol=1e-6
    )
    np.testing.assert_array_equal(np.asarray(M.world_to_cell(xy, cfg)), np.asarray(cells))
    np.testing.assert_array_equal(np.asarray(M.in_grid(cells, cfg)), [True, True, True, False])
    st = M.init_map(cfg)
    assert M.map_memory_bytes(cfg) == sum(a.nbytes for a in st) == 6 * 80 * 60
    with pytest.raises(ValueError):
        M.MapConfig(distance="euclid")
