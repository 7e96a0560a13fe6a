"""Sensor and actuation noise (`envs.sensors`): each model against hand-computed cases, zero
noise bitwise exact, noisy moves in the step, and the CLI (noise reaches the agent only)."""


import jax
import jax.numpy as jnp
import numpy as np

from cli_helpers import cli_many, one_sentence
from env_helpers import CFG, LAYOUT, functions, task
from envs import actions as A
from envs import env as E
from envs import sensors as S
from envs.camera import CameraConfig
from envs.navigation import LATTICE

CAM = CameraConfig(resolution=64, fovy_deg=90.0)


def noise(**kw):
    return S.no_noise()._replace(**{k: jnp.float32(v) for k, v in kw.items()})


def wall_depth(z, cam=CAM):
    """Ray depth of a plane facing the camera at axial distance z."""
    from envs.camera import pixel_directions_camera

    d = pixel_directions_camera(cam)
    return jnp.asarray(z / -d[..., 2], jnp.float32)


def test_axial_sigma_hand_computed():
    # Nguyen et al. 2012: 0.0012 + 0.0019 (z - 0.4)^2 at normal incidence
    np.testing.assert_allclose(S.axial_sigma(jnp.float32(1.0), 0.0), 0.0012 + 0.0019 * 0.36,
                               rtol=1e-6)
    np.testing.assert_allclose(S.axial_sigma(jnp.float32(3.0), 0.0), 0.0012 + 0.0019 * 6.76,
                               rtol=1e-6)
    t = np.deg2rad(60.0)
    np.testing.assert_allclose(S.axial_sigma(jnp.float32(2.0), jnp.float32(t)),
                               0.0012 + 0.0019 * 2.56 + 0.0001 / np.sqrt(2) * t ** 2
                               / (np.pi / 2 - t) ** 2, rtol=1e-5)


def test_incidence_of_a_facing_wall_and_a_depth_step():
    theta, edge = S.incidence_and_edges(wall_depth(2.0), CAM)
    # a fronto-parallel wall: the angle to the normal is the pixel ray's angle off the axis
    from envs.camera import pixel_directions_camera

    off_axis = np.arccos(-pixel_directions_camera(CAM)[..., 2])
    np.testing.assert_allclose(np.asarray(theta)[2:-2, 2:-2], off_axis[2:-2, 2:-2], atol=2e-3)
    assert not np.any(np.asarray(edge))
    # a step in depth is an edge on both sides
    d = wall_depth(2.0).at[:, 32:].set(wall_depth(3.0)[:, 32:])
    _, edge = S.incidence_and_edges(d, CAM)
    assert np.all(np.asarray(edge)[:, 31:33]) and not np.any(np.asarray(edge)[:, :30])


def test_zero_noise_is_bitwise_exact(roomr_small):
    reset, _, _ = functions()
    state = reset(task(roomr_small[0], 0), 0)
    observe = jax.jit(S.observe, static_argnums=(5, 6))  # as the episode program runs it
    for k in range(3):
        seen = observe(jax.random.PRNGKey(k), state.obs, jnp.ones(3), jnp.zeros(3),
                       S.no_noise(), CFG.camera, LATTICE)
        for name in ("rgb", "depth", "pose"):
            a, b = np.asarray(getattr(seen, name)), np.asarray(getattr(state.obs, name))
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    g = S.exposure(jax.random.PRNGKey(0), S.no_noise())
    assert np.asarray(g).tobytes() == np.ones(3, np.float32).tobytes()


def test_depth_noise_grows_with_distance_and_is_quantised():
    n = noise(depth_noise=1.0)
    spread = []
    for z in (1.0, 3.0):
        exact = wall_depth(z)
        out = np.stack([np.asarray(S.noisy_depth(jax.random.PRNGKey(k), exact, n, CAM))
                        for k in range(8)])
        centre = (slice(None), slice(24, 40), slice(24, 40))  # near the axis: theta < 15 deg
        err = (out - np.asarray(exact)[None])[centre]
        spread.append(err.std())
        step = S.QUANT_PER_M2 * np.asarray(exact)[None][centre] ** 2
        q = out[centre] / step
        np.testing.assert_allclose(q, np.round(q), atol=2e-3)  # on the disparity grid
    # sigma and the quantisation step both grow with z^2: 1 m -> 3 m is about 5x
    assert 3.0 < spread[1] / spread[0] < 8.0
    sig3 = float(S.axial_sigma(jnp.float32(3.0), 0.0))
    step3 = S.QUANT_PER_M2 * 9.0
    assert 0.8 * sig3 < spread[1] < 1.3 * np.sqrt(sig3 ** 2 + step3 ** 2 / 12)


def test_dropout_only_at_grazing_angles_and_edges():
    d = wall_depth(2.0).at[:, 32:].set(wall_depth(3.0)[:, 32:])
    theta, edge = S.incidence_and_edges(d, CAM)
    risky = np.asarray((theta > np.deg2rad(S.GRAZING_DEG)) | edge)
    out = np.asarray(S.noisy_depth(jax.random.PRNGKey(0), d, noise(depth_dropout=1.0), CAM))
    np.testing.assert_array_equal(out == 0.0, risky)
    np.testing.assert_array_equal(out[~risky], np.asarray(d)[~risky])  # no other change
    half = np.asarray(S.noisy_depth(jax.random.PRNGKey(0), d, noise(depth_dropout=0.5), CAM))
    assert 0.3 < (half == 0).sum() / risky.sum() < 0.7
    miss = jnp.full((64, 64), CAM.max_range, jnp.float32)  # misses stay misses
    out = S.noisy_depth(jax.random.PRNGKey(0), miss, noise(depth_noise=2.0, depth_dropout=1.0),
                        CAM)
    assert np.all(np.asarray(out) == CAM.max_range)


def test_colour_noise_and_exposure():
    rgb = jnp.full((64, 64, 3), 128, jnp.uint8)
    out = np.asarray(S.noisy_rgb(jax.random.PRNGKey(0), rgb, jnp.ones(3), noise(rgb_noise=0.02)))
    assert out.dtype == np.uint8 and abs(out.astype(float).std() - 0.02 * 255) < 0.5
    gains = np.stack([np.asarray(S.exposure(jax.random.PRNGKey(k), noise(exposure_change=0.2)))
                      for k in range(400)])
    np.testing.assert_allclose(np.log(gains).std(0), np.sqrt(0.2 ** 2 + 0.1 ** 2), rtol=0.15)
    g = jnp.array([1.5, 1.0, 0.5], jnp.float32)
    out = np.asarray(S.noisy_rgb(jax.random.PRNGKey(0), rgb, g, S.no_noise()))
    np.testing.assert_array_equal(out[0, 0], [192, 128, 64])


def test_pose_reading_drift_and_dead_reckoning():
    pose = jnp.array([1.27, 0.74, 1.5, np.pi / 2, 0.0], jnp.float32)
    drift = jnp.array([0.01, -0.02, 0.05], jnp.float32)
    r = np.asarray(S.pose_reading(pose, drift, noise(move_noise=0.03), LATTICE))
    # the agent believes the cell it commanded (1.25, 0.75), plus the drift
    np.testing.assert_allclose(r, [1.26, 0.73, 1.5, np.pi / 2 + 0.05, 0.0], atol=1e-6)
    r = np.asarray(S.pose_reading(pose, drift, S.no_noise(), LATTICE))
    np.testing.assert_allclose(r, [1.28, 0.72, 1.5, np.pi / 2 + 0.05, 0.0], atol=1e-6)
    steps = jnp.stack([S.drift_step(jax.random.PRNGKey(k), jnp.zeros(3),
                                    noise(pose_drift=0.01, heading_drift=2.0))
                       for k in range(300)])
    np.testing.assert_allclose(np.asarray(steps).std(0), [0.01, 0.01, np.deg2rad(2.0)],
                               rtol=0.15)


def test_a_noisy_move_lands_off_its_cell_unless_that_spot_is_blocked(roomr_small):
    reset, step, _ = functions()
    state = reset(task(roomr_small[0], 0), 0)
    zero3 = jnp.zeros(3, jnp.float32)
    exact = step(state, A.MOVE_AHEAD, zero3)
    moved = bool(np.any(np.asarray(exact.xy) != np.asarray(state.xy)))
    noisy_step = jax.jit(lambda s, off: E.step(CFG, s, A.MOVE_AHEAD, zero3, move_offset=off))
    same = noisy_step(state, jnp.zeros(2, jnp.float32))
    assert np.asarray(same.xy).tobytes() == np.asarray(exact.xy).tobytes()
    assert np.asarray(same.obs.depth).tobytes() == np.asarray(exact.obs.depth).tobytes()
    off = jnp.array([0.03, -0.02], jnp.float32)
    out = noisy_step(state, off)
    if moved:
        np.testing.assert_allclose(np.asarray(out.xy), np.asarray(exact.xy) + [0.03, -0.02],
                                   atol=1e-6)
    # an offset into a wall keeps the agent on its cell
    wall = int(LAYOUT.walls[0])
    into = np.asarray(state.sim.geom_xpos)[wall, :2] - np.asarray(exact.xy)
    far = noisy_step(state, jnp.asarray(into, jnp.float32))
    np.testing.assert_array_equal(np.asarray(far.xy), np.asarray(exact.xy))
    assert moved


# The noisy `cavr eval` (same seed twice bitwise; the truth is the noiseless run's, the
# agent's view is not) is in tests/test_sharding.py, beside the noiseless run it compares with.


def test_bad_noise_values_get_one_sentence(tmp_path):
    cases = (("depth_noise=-1", "must be >= 0.0"), ("rgb_noise=nan", "between 0.0 and 1.0"),
             ("move_noise=0.5", "between 0.0 and 0.1"), ("depth_noise=inf", "must be >= 0.0"))
    outs = [tmp_path / f"x{i}" for i in range(len(cases))]
    runs = cli_many(*(("eval", "--set", item, "--out", str(o)) for (item, _), o in
                      zip(cases, outs)))  # one interpreter for the four
    for (item, needle), r, o in zip(cases, runs, outs):
        assert one_sentence(r) and needle in r.stderr, (item, r.stderr)
        assert not o.exists(), item
