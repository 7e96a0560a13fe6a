"""cavr_jax.geometry against an independent float64 NumPy reading of docs/CONVENTIONS.md."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax import geometry as G

INTR = G.Intrinsics(width=32, height=32, fovy_deg=90.0, max_range=20.0)


def ref_rotation(yaw, pitch):
    f = np.array(
        [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)]
    )
    r = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    u = np.cross(r, f)
    return np.stack([r, u, -f], axis=1)


def ref_world_rays(pose, h, w, fovy_deg):
    """(H, W, 3) unit world rays, pixel by pixel."""
    f_px = (h / 2) / math.tan(math.radians(fovy_deg) / 2)
    rot = ref_rotation(pose[3], pose[4])
    out = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            d = np.array([j + 0.5 - w / 2, -(i + 0.5 - h / 2), -f_px])
            out[i, j] = rot @ (d / np.linalg.norm(d))
    return out


def random_pose(rng):
    return np.array(
        [
            rng.uniform(-3, 3),
            rng.uniform(-3, 3),
            1.5,
            rng.uniform(-np.pi, np.pi),
            math.radians(rng.choice([-60, -30, 0, 30])),
        ]
    )


depth_to_world = jax.jit(G.depth_to_world, static_argnums=2)


def test_focal_and_directions():
    assert INTR.focal_px == pytest.approx(16.0)  # (32 / 2) / tan(45 deg)
    assert G.Intrinsics(64, 64, 60.0).focal_px == pytest.approx(32 / math.tan(math.radians(30)))
    dirs = np.asarray(G.ray_directions_camera(INTR))
    ident = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    # world rays are R @ d_cam / |d_cam|
    rays = ref_world_rays(ident, 32, 32, 90.0)
    np.testing.assert_allclose(dirs @ ref_rotation(0.0, 0.0).T, rays, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rotation_matches_reference(seed):
    rng = np.random.default_rng(seed)
    for _ in range(5):
        pose = random_pose(rng)
        rot = np.asarray(G.camera_rotation(jnp.asarray(pose, jnp.float32)))
        np.testing.assert_allclose(rot, ref_rotation(pose[3], pose[4]), atol=1e-6)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-5)


def test_pose_sanity_cases():
    def forward(yaw, pitch):
        rot = np.asarray(G.camera_rotation(jnp.array([0.0, 0.0, 1.5, yaw, pitch])))
        return rot @ np.array([0.0, 0.0, -1.0]), rot @ np.array([1.0, 0.0, 0.0])

    fwd, right = forward(0.0, 0.0)
    np.testing.assert_allclose(fwd, [1, 0, 0], atol=1e-6)  # yaw 0 looks along +x
    np.testing.assert_allclose(right, [0, -1, 0], atol=1e-6)  # right of +x is -y
    fwd, _ = forward(math.pi / 2, 0.0)
    np.testing.assert_allclose(fwd, [0, 1, 0], atol=1e-6)  # yaw pi/2 looks along +y
    fwd, _ = forward(0.0, math.radians(30))
    assert fwd[2] > 0.49  # positive pitch looks up
    fwd, _ = forward(0.0, math.radians(-60))
    assert fwd[2] < -0.86
    # image rows: row 0 is the top (higher z), the last column is on the right (-y at yaw 0)
    pts = np.asarray(depth_to_world(jnp.ones((32, 32)), jnp.array([0, 0, 1.5, 0, 0.0]), INTR))
    assert (pts[0, :, 2] > pts[-1, :, 2]).all()
    assert (pts[:, -1, 1] < pts[:, 0, 1]).all()
    # the four central pixels straddle the optical axis
    np.testing.assert_allclose(pts[15:17, 15:17, :2].mean(axis=(0, 1)), [1.0, 0.0], atol=1e-3)


@pytest.mark.parametrize("seed", [3, 4])
def test_depth_to_world_matches_reference(seed):
    rng = np.random.default_rng(seed)
    pose = random_pose(rng)
    depth = rng.uniform(0.1, 10.0, (32, 32)).astype(np.float32)
    got = np.asarray(depth_to_world(jnp.asarray(depth), jnp.asarray(pose, jnp.float32), INTR))
    ref = pose[:3] + depth[..., None].astype(np.float64) * ref_world_rays(pose, 32, 32, 90.0)
    np.testing.assert_allclose(got, ref, atol=2e-4)
    # the egocentric points are at the right distance
    ego = np.asarray(G.depth_to_egocentric(jnp.asarray(depth), INTR))
    np.testing.assert_allclose(np.linalg.norm(ego, axis=-1), depth, rtol=1e-6)


def plane_depth(pose, normal, offset, h, w, fovy, max_range):
    """Ray depth of the plane n . x = c, max_range where the ray misses it."""
    rays = ref_world_rays(pose, h, w, fovy)
    denom = rays @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (offset - pose[:3] @ normal) / denom
    hit = (denom != 0) & (t > 0) & (t < max_range)
    return np.where(hit, t, max_range).astype(np.float32), hit


@pytest.mark.parametrize(
    "pose,normal,offset",
    [
        ([0.3, -0.2, 1.5, 0.7, math.radians(-60)], [0.0, 0.0, 1.0], 0.0),  # the floor
        ([1.0, 2.0, 1.5, -2.0, 0.0], [math.cos(-2.0), math.sin(-2.0), 0.0], -1.0),  # a wall
        ([0.0, 0.0, 1.5, 0.4, math.radians(-30)], [0.3, -0.5, 0.8], -0.4),  # tilted
    ],
)
def test_plane_backprojects_onto_plane(pose, normal, offset):
    pose = np.array(pose)
    normal = np.array(normal) / np.linalg.norm(normal)
    depth, hit = plane_depth(pose, normal, offset, 32, 32, 90.0, 20.0)
    assert hit.sum() > 100
    pts = np.asarray(depth_to_world(jnp.asarray(depth), jnp.asarray(pose, jnp.float32), INTR))
    resid = pts[hit] @ normal - offset
    assert np.abs(resid).max() < 1e-4
    valid = np.asarray(G.valid_depth(jnp.asarray(depth), 20.0))
    np.testing.assert_array_equal(valid, hit)


def test_valid_depth():
    d = jnp.array([0.0, 0.5, 19.99, 20.0, 25.0, jnp.inf, jnp.nan, -1.0])
    np.testing.assert_array_equal(
        np.asarray(G.valid_depth(d, 20.0)), [False, True, True, False, False, False, False, False]
    )
    # max_range may be traced
    f = jax.jit(lambda d, m: G.valid_depth(d, m))
    np.testing.assert_array_equal(np.asarray(f(d, 1.0)), [False, True] + [False] * 6)


def test_vmap_over_frames():
    rng = np.random.default_rng(5)
    poses = np.stack([random_pose(rng) for _ in range(4)]).astype(np.float32)
    depths = rng.uniform(0.5, 5.0, (4, 32, 32)).astype(np.float32)
    batched = jax.jit(jax.vmap(G.depth_to_world, in_axes=(0, 0, None)), static_argnums=2)
    got = np.asarray(batched(jnp.asarray(depths), jnp.asarray(poses), INTR))
    for b in range(4):
        ref = poses[b, :3] + depths[b][..., None] * ref_world_rays(poses[b], 32, 32, 90.0)
        np.testing.assert_allclose(got[b], ref, atol=2e-4)
