"""The diff-cloud against NumPy references: change masks, voxel de-duplication, overflow."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax import changes
from cavr_jax.changes import DiffCloudConfig, change_masks, insert_points, update_diff_cloud
from cavr_jax.features import FeatureConfig, pixel_features
from cavr_jax.geometry import Intrinsics

H = 40
INTR = Intrinsics(width=H, height=H)
FCFG = FeatureConfig()
CFG = DiffCloudConfig(capacity=2048, feat_dim=FCFG.dim)
POSE = np.array([0.0, 0.0, 1.5, 0.0, -math.radians(30)], np.float32)
BOX_A = (np.array([1.6, -0.7, 0.0]), np.array([2.0, -0.3, 0.4]), (200, 30, 30))
BOX_B = (np.array([1.7, 0.3, 0.0]), np.array([2.1, 0.7, 0.4]), (30, 60, 210))


# ---------------------------------------------------------------- NumPy scene and references
def np_rays(pose, h=H, fovy=90.0):
    """World unit ray of every pixel, straight from docs/CONVENTIONS.md (float64)."""
    f_px = (h / 2) / np.tan(np.radians(fovy) / 2)
    jj, ii = np.meshgrid(np.arange(h) + 0.5 - h / 2, np.arange(h) + 0.5 - h / 2, indexing="xy")
    d = np.stack([jj, -ii, np.full_like(jj, -f_px)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    y, p = float(pose[3]), float(pose[4])
    f = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)])
    r = np.array([np.sin(y), -np.cos(y), 0.0])
    rot = np.stack([r, np.cross(r, f), -f], 1)
    return d @ rot.T


def render(pose, boxes, h=H, max_range=20.0, wall=4.0):
    """Ray-cast a floor (z=0), a wall x=wall up to z=2.5 (misses above) and shaded boxes."""
    o, d = np.asarray(pose[:3], np.float64), np_rays(pose, h)
    t = np.full((h, h), np.inf)
    rgb = np.zeros((h, h, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        tw = np.where(d[..., 0] > 0, (wall - o[0]) / d[..., 0], np.inf)
        tw = np.where(o[2] + tw * d[..., 2] <= 2.5, tw, np.inf)
        for tt, col in ((tf, (120, 120, 120)), (tw, (210, 190, 150))):
            hit = tt < t
            t, rgb = np.where(hit, tt, t), np.where(hit[..., None], col, rgb)
        for lo, hi, col in boxes:
            t1, t2 = (lo - o) / d, (hi - o) / d
            near, far = np.minimum(t1, t2), np.maximum(t1, t2)
            tn, tx = np.nanmax(near, -1), np.nanmin(far, -1)
            hit = (tn <= tx) & (tn > 0) & (tn < t)
            shade = np.array([1.0, 0.8, 0.65])[np.nanargmax(near, -1)]
            t = np.where(hit, tn, t)
            rgb = np.where(hit[..., None], np.asarray(col) * shade[..., None], rgb)
    depth = np.where(np.isfinite(t), t, max_range).astype(np.float32)
    return depth, np.round(rgb).astype(np.uint8)


def ref_masks(wd, wp, ud, up, thr, floor, max_range=20.0):
    """Per-pixel rule in NumPy: both real returns, depth change beyond thr, above the floor."""
    wx = wp[:3] + wd[..., None].astype(np.float64) * np_rays(wp)
    ux = up[:3] + ud[..., None].astype(np.float64) * np_rays(up)
    ok = (wd > 0) & (wd < max_range) & (ud > 0) & (ud < max_range)
    diff, thr = ud - wd, np.float32(thr)
    return (
        ok & (diff > thr) & (wx[..., 2] >= floor),
        ok & (-diff > thr) & (ux[..., 2] >= floor),
        wx,
        ux,
    )


def _keys(xyz, voxel):
    """Voxel keys as documented: floor(xyz * float32(1 / voxel)), all in float32."""
    inv = np.float32(1.0) / np.float32(voxel)
    return np.floor(np.asarray(xyz, np.float32) * inv).astype(np.int64)


class RefPart:
    """Sequential reference buffer: first point of each voxel, in arrival order."""

    def __init__(self, capacity, voxel):
        self.capacity, self.voxel = capacity, np.float32(voxel)
        self.points, self.overflow = {}, 0

    def insert(self, xyz, feat, mask):
        keys = _keys(xyz, self.voxel)
        for i in np.flatnonzero(mask):
            k = tuple(keys[i])
            if k in self.points:
                continue
            if len(self.points) < self.capacity:
                self.points[k] = (np.asarray(xyz[i]), np.asarray(feat[i]))
            else:
                self.overflow += 1


def as_dict(part):
    """Our part as {voxel: (xyz, feat)}; also checks buffer invariants."""
    n = int(part.count)
    valid = np.asarray(part.valid)
    assert valid[:n].all() and not valid[n:].any()
    vox = np.asarray(part.voxel)[:n]
    assert len({tuple(v) for v in vox}) == n, "a voxel is stored twice"
    table = np.asarray(part.table)
    assert sorted(table[table >= 0].tolist()) == list(range(n))
    xyz, feat = np.asarray(part.xyz), np.asarray(part.feat)
    return {tuple(v): (xyz[i], feat[i]) for i, v in enumerate(vox)}


def assert_same(part, ref):
    ours = as_dict(part)
    assert set(ours) == set(ref.points)
    for k, (x, f) in ref.points.items():
        np.testing.assert_array_equal(ours[k][0], x)
        np.testing.assert_array_equal(ours[k][1], f)
    assert int(part.overflow) == ref.overflow and int(part.probe_overflow) == 0


# ---------------------------------------------------------------- jitted functions
_INSERT = jax.jit(insert_points, static_argnums=(4, 5))
_PF = jax.jit(pixel_features, static_argnums=1)
_MASKS = jax.jit(change_masks, static_argnums=4)
_UPDATE = jax.jit(update_diff_cloud, static_argnums=(8, 10))


def _grid_points(rng, n, span, voxel=0.02):
    """Points at voxel centres +- 0.4 voxel (far from voxel faces), many repeated voxels."""
    cells = rng.integers(-span, span, (n, 3))
    return ((cells + 0.5 + rng.uniform(-0.4, 0.4, (n, 3))) * voxel).astype(np.float32)


# ---------------------------------------------------------------- tests
def test_change_masks_match_numpy(rng):
    wd = rng.uniform(0.5, 5.0, (H, H)).astype(np.float32)
    ud = (wd + rng.choice([-1.0, 0.0, 1.0], (H, H)) * rng.uniform(0.0, 0.6, (H, H))).astype(
        np.float32
    )
    wd[rng.random((H, H)) < 0.1] = 20.0  # misses
    ud[rng.random((H, H)) < 0.1] = 20.0
    ud[rng.random((H, H)) < 0.05] = 0.0
    pose = np.array([0.3, -0.2, 1.5, 0.7, -math.radians(30)], np.float32)
    for thr, floor in ((0.1, -np.inf), (0.25, 0.01), (0.0, 0.5)):
        m, p, wx, ux = (np.asarray(a) for a in _MASKS(wd, pose, ud, pose, INTR, thr, floor))
        rm, rp, rwx, rux = ref_masks(wd, pose, ud, pose, thr, floor)
        # Depth differences are float32 in both; only z vs the floor margin can differ by ulps.
        sure = (np.abs(rwx[..., 2] - floor) > 1e-4) & (np.abs(rux[..., 2] - floor) > 1e-4)
        assert sure.mean() > 0.95
        np.testing.assert_array_equal(m[sure], rm[sure])
        np.testing.assert_array_equal(p[sure], rp[sure])
        np.testing.assert_allclose(wx, rwx, atol=1e-4)
        np.testing.assert_allclose(ux, rux, atol=1e-4)
        assert not (m & p).any() and not m[(wd >= 20) | (ud >= 20)].any()


@pytest.mark.parametrize("capacity", [4096, 700, 40])
def test_insert_dedups_like_sequential_reference(capacity, rng):
    """Until the buffer fills: the sequential reference point for point. After: the order of
    filling may differ, but the count is min(C, distinct voxels seen) and every candidate whose
    voxel is not stored is counted in overflow."""
    cfg = DiffCloudConfig(capacity=capacity, feat_dim=4)
    part, ref = changes.empty_part(cfg), RefPart(capacity, cfg.voxel_size)
    seen = set()
    for frame in range(4):
        xyz = _grid_points(rng, 512, 6 + 4 * frame)
        feat = rng.normal(size=(512, 4)).astype(np.float32)
        mask = rng.random(512) < 0.7
        before = int(part.overflow)
        part = _INSERT(part, xyz, feat, mask, cfg.voxel_size, cfg.probes)
        ref.insert(xyz, feat, mask)
        keys = [tuple(k) for k in _keys(xyz, cfg.voxel_size)[mask]]
        seen |= set(keys)
        if ref.overflow == 0:
            assert_same(part, ref)
        stored = as_dict(part)
        assert int(part.count) == min(capacity, len(seen))
        assert int(part.overflow) - before == sum(k not in stored for k in keys)
        for k, (x, _) in stored.items():  # every stored point is a real point of its voxel
            assert tuple(_keys(x[None], cfg.voxel_size)[0]) == k
    assert int(part.probe_overflow) == 0
    assert (ref.overflow > 0) == (capacity < 4096)


_INSERT_CHUNK = jax.jit(insert_points, static_argnums=(4, 5, 6))


def test_chunked_insert_equals_probing_all_points_at_once(rng):
    """Up to `chunk` masked points: every field bit for bit as with all N points probing at
    once (chunk=N); more: the same voxels and points, only their slots come later; none
    masked: nothing changes."""
    cfg = DiffCloudConfig(capacity=2048, feat_dim=3)
    n = 600
    at_once = chunked = changes.empty_part(cfg)
    for frame, share in enumerate((0.05, 0.1, 0.0, 0.08)):  # at most ~60 of 600 masked
        xyz = _grid_points(rng, n, 5 + 3 * frame)
        feat = rng.normal(size=(n, 3)).astype(np.float32)
        mask = rng.random(n) < share
        at_once = _INSERT_CHUNK(at_once, xyz, feat, mask, cfg.voxel_size, cfg.probes, n)
        chunked = _INSERT_CHUNK(chunked, xyz, feat, mask, cfg.voxel_size, cfg.probes, 64)
        assert mask.sum() <= 64
        for name, a, b in zip(at_once._fields, at_once, chunked):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    xyz, feat = _grid_points(rng, n, 12), rng.normal(size=(n, 3)).astype(np.float32)
    mask = rng.random(n) < 0.6
    a = _INSERT_CHUNK(at_once, xyz, feat, mask, cfg.voxel_size, cfg.probes, n)
    b = _INSERT_CHUNK(chunked, xyz, feat, mask, cfg.voxel_size, cfg.probes, 64)  # 6 chunks
    assert as_dict(a).keys() == as_dict(b).keys() and int(a.count) == int(b.count)
    for k, (x, f) in as_dict(a).items():
        np.testing.assert_array_equal(as_dict(b)[k][0], x)
        np.testing.assert_array_equal(as_dict(b)[k][1], f)
    assert int(b.overflow) == int(a.overflow) == 0 and int(b.probe_overflow) == 0
    none = _INSERT_CHUNK(b, xyz, feat, np.zeros(n, bool), cfg.voxel_size, cfg.probes, 64)
    for name, x, y in zip(b._fields, b, none):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


def test_probe_overflow_is_counted_never_silent(rng):
    """With one probing round collisions go unresolved: counted, and every candidate is
    either in a stored voxel or counted."""
    cfg = DiffCloudConfig(capacity=256, feat_dim=1, probes=1, table_factor=1)
    part = changes.empty_part(cfg)
    xyz = _grid_points(rng, 400, 5)
    mask = np.ones(400, bool)
    part = _INSERT(part, xyz, np.zeros((400, 1), np.float32), mask, cfg.voxel_size, 1)
    stored = set(as_dict(part))
    keys = [tuple(k) for k in _keys(xyz, cfg.voxel_size)]
    missing = sum(k not in stored for k in keys)
    assert int(part.probe_overflow) > 0
    assert int(part.overflow) + int(part.probe_overflow) == missing


def _scene_frames():
    wd, wrgb = render(POSE, [BOX_A])  # goal: box A present
    ud, urgb = render(POSE, [BOX_B])  # shuffled: A gone, B added
    wf = np.asarray(_PF(jnp.asarray(wrgb), FCFG))
    uf = np.asarray(_PF(jnp.asarray(urgb), FCFG))
    return wd, wf, ud, uf


def _inside(x, box, tol=1e-3):
    lo, hi, _ = box
    return np.all((x >= lo - tol) & (x <= hi + tol), axis=-1)


def test_scene_moved_and_protruding_parts():
    wd, wf, ud, uf = _scene_frames()
    assert (wd >= 20).any() and (ud >= 20).any()  # the scene has misses
    thr = 0.1
    cloud = _UPDATE(changes.empty_diff_cloud(CFG), wd, wf, POSE, ud, uf, POSE, True, INTR, thr, CFG)
    m, p, wx, ux = (np.asarray(a) for a in _MASKS(wd, POSE, ud, POSE, INTR, thr, CFG.floor_margin))
    rm, rp, _, _ = ref_masks(wd, POSE, ud, POSE, thr, CFG.floor_margin)
    np.testing.assert_array_equal(m, rm)
    np.testing.assert_array_equal(p, rp)
    ref_m, ref_p = RefPart(CFG.capacity, CFG.voxel_size), RefPart(CFG.capacity, CFG.voxel_size)
    ref_m.insert(wx.reshape(-1, 3), wf.reshape(-1, CFG.feat_dim), m.ravel())
    ref_p.insert(ux.reshape(-1, 3), uf.reshape(-1, CFG.feat_dim), p.ravel())
    assert_same(cloud.moved, ref_m)
    assert_same(cloud.protruding, ref_p)
    mv = np.asarray(cloud.moved.xyz)[np.asarray(cloud.moved.valid)]
    pr = np.asarray(cloud.protruding.xyz)[np.asarray(cloud.protruding.valid)]
    assert len(mv) > 15 and len(pr) > 15
    assert _inside(mv, BOX_A).all() and _inside(pr, BOX_B).all()  # walk pts on A, unsh on B
    assert (mv[:, 2] >= CFG.floor_margin).all() and (pr[:, 2] >= CFG.floor_margin).all()
    # The features are those of the pixels the points came from (red A, blue B).
    red, blue = (np.asarray(_PF(jnp.asarray(render(POSE, [b])[1]), FCFG)) for b in (BOX_A, BOX_B))
    red, blue = red[np.asarray(m)].mean(0), blue[np.asarray(p)].mean(0)
    fm = np.asarray(cloud.moved.feat)[np.asarray(cloud.moved.valid)].mean(0)
    fp = np.asarray(cloud.protruding.feat)[np.asarray(cloud.protruding.valid)].mean(0)
    assert fm @ red > 2 * (fm @ blue) and fp @ blue > 2 * (fp @ red)


def test_threshold_sweep_in_one_vmapped_call():
    wd, wf, ud, uf = _scene_frames()
    thrs = jnp.asarray([0.02, 0.1, 0.3, 0.6, 5.0], jnp.float32)
    sweep = jax.jit(
        jax.vmap(
            lambda t: update_diff_cloud(
                changes.empty_diff_cloud(CFG), wd, wf, POSE, ud, uf, POSE, True, INTR, t, CFG
            )
        )
    )(thrs)
    counts = []
    for i, thr in enumerate(np.asarray(thrs)):
        m, p, wx, ux = (np.asarray(a) for a in _MASKS(wd, POSE, ud, POSE, INTR, thr, 0.01))
        ref_m = RefPart(CFG.capacity, CFG.voxel_size)
        ref_m.insert(wx.reshape(-1, 3), wf.reshape(-1, CFG.feat_dim), m.ravel())
        ref_p = RefPart(CFG.capacity, CFG.voxel_size)
        ref_p.insert(ux.reshape(-1, 3), uf.reshape(-1, CFG.feat_dim), p.ravel())
        room = jax.tree.map(lambda a, i=i: a[i], sweep)
        assert_same(room.moved, ref_m)
        assert_same(room.protruding, ref_p)
        counts.append(int(room.moved.count) + int(room.protruding.count))
    assert counts == sorted(counts, reverse=True) and counts[0] > counts[-2] > 0 == counts[-1]


def test_not_aligned_is_a_no_op_and_repeat_is_idempotent():
    wd, wf, ud, uf = _scene_frames()
    cloud = _UPDATE(changes.empty_diff_cloud(CFG), wd, wf, POSE, ud, uf, POSE, True, INTR, 0.1, CFG)
    same = _UPDATE(cloud, ud, uf, POSE, wd, wf, POSE, False, INTR, 0.1, CFG)
    jax.tree.map(np.testing.assert_array_equal, same, cloud)
    again = _UPDATE(cloud, wd, wf, POSE, ud, uf, POSE, True, INTR, 0.1, CFG)
    jax.tree.map(np.testing.assert_array_equal, again, cloud)  # every voxel already present
    assert bool(changes.poses_aligned(POSE, POSE + np.float32([0, 0, 0, 2 * np.pi, 0])))
    assert not bool(changes.poses_aligned(POSE, POSE + np.float32([0.25, 0, 0, 0, 0])))


def test_scan_and_room_vmap_equal_sequential_updates():
    poses = np.stack([POSE, POSE + np.float32([0, 0.2, 0, 0.3, 0]), POSE])
    frames = [render(p, [BOX_A]) + render(p, [BOX_B]) for p in poses]
    wd, wrgb, ud, urgb = (np.stack([f[i] for f in frames]) for i in range(4))
    aligned = np.array([True, True, False])
    cfg = DiffCloudConfig(capacity=40, feat_dim=FCFG.dim)  # overflows: counted in both paths
    args = (wd, wrgb, poses, ud, urgb, poses, aligned)
    seq = changes.empty_diff_cloud(cfg)
    for t in range(3):
        wf, uf = _PF(wrgb[t], FCFG), _PF(urgb[t], FCFG)
        seq = _UPDATE(seq, wd[t], wf, poses[t], ud[t], uf, poses[t], aligned[t], INTR, 0.1, cfg)
    assert int(seq.moved.overflow) + int(seq.protruding.overflow) > 0
    # Two rooms in one vmapped scan: room 1 sees swapped phases (A added, B removed).
    rooms = jax.jit(jax.vmap(lambda c, *a: changes.scan_diff_cloud(c, *a, INTR, 0.1, cfg, FCFG)))
    swapped = (ud, urgb, poses, wd, wrgb, poses, aligned)
    batch = rooms(
        jax.tree.map(lambda a: jnp.stack([a, a]), changes.empty_diff_cloud(cfg)),
        *(np.stack([x, y]) for x, y in zip(args, swapped)),
    )
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[0], b, atol=1e-6), batch, seq)
    room1 = jax.tree.map(lambda a: a[1], batch)  # swapped phases swap the parts
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6),
        (room1.moved, room1.protruding),
        (seq.protruding, seq.moved),
    )


def test_memory_formula_and_config():
    state = changes.empty_diff_cloud(CFG)
    assert changes.memory_bytes(CFG) == sum(a.nbytes for a in jax.tree.leaves(state))
    assert CFG.table_size == 4096 and DiffCloudConfig(capacity=3000).table_size == 8192
    with pytest.raises(ValueError):
        DiffCloudConfig(capacity=0)
    with pytest.raises(ValueError):
        changes.scan_diff_cloud(state, *([None] * 7), INTR, 0.1, DiffCloudConfig(feat_dim=5), FCFG)
