"""PointNet++ encoder: FPS and ball query against NumPy references, encoder properties."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cavr_jax import pointnet2
from cavr_jax.pointnet2 import (
    EncoderConfig,
    ball_query,
    encode,
    encode_batch,
    farthest_point_sampling,
    init_encoder,
    resample_points,
)

N_POINTS = 24
from tiny_encoder import TINY  # noqa: E402

fps_jit = jax.jit(farthest_point_sampling, static_argnums=2)
ball_query_jit = jax.jit(ball_query, static_argnums=(3, 4))


def fps_reference(points, valid, num_samples, start_index):
    """Plain NumPy FPS with the documented start and repeat rules."""
    points = np.asarray(points, np.float32)
    valid = np.asarray(valid, bool)
    n_valid = int(valid.sum())
    start = start_index if valid[start_index] else int(np.argmax(valid))
    picks = [start]
    min_dist = np.where(valid, np.float32(np.inf), np.float32(-1.0)).astype(np.float32)
    for _ in range(1, num_samples):
        diff = points - points[picks[-1]]
        dist = np.sum(diff * diff, axis=-1, dtype=np.float32)
        min_dist = np.where(valid, np.minimum(min_dist, dist), np.float32(-1.0))
        picks.append(int(np.argmax(min_dist)))
    return np.array(
        [picks[i] if i < n_valid else picks[i % max(n_valid, 1)] for i in range(num_samples)]
    )


# Generic floats, and a coarse grid whose exact squared distances make many ties. XLA on the
# CPU flushes subnormal floats to zero and NumPy does not, so coordinates under 1e-6 in size
# are 0 here: squared distances of smaller ones can be subnormal (hypothesis found 2.9e-21).
cloud = st.one_of(
    hnp.arrays(np.float32, (N_POINTS, 3), elements=st.floats(-4.0, 4.0, width=32).map(
        lambda x: 0.0 if abs(x) < 1e-6 else x)),
    hnp.arrays(np.float32, (N_POINTS, 3), elements=st.integers(-4, 4).map(lambda i: i / 2)),
)


def min_pairwise_sq_dist(points):
    diff = points[:, None, :] - points[None, :, :]
    dist = np.sum(diff * diff, axis=-1, dtype=np.float32)
    return dist[~np.eye(len(points), dtype=bool)].min() if len(points) > 1 else np.inf


@settings(max_examples=100, deadline=None)
@given(
    points=cloud,
    valid=hnp.arrays(bool, (N_POINTS,)),
    start=st.integers(0, N_POINTS - 1),
    num_samples=st.sampled_from([8, 30]),
)
def test_fps_matches_numpy_loop(points, valid, start, num_samples):
    got = np.asarray(fps_jit(jnp.asarray(points), jnp.asarray(valid), num_samples, start))
    np.testing.assert_array_equal(got, fps_reference(points, valid, num_samples, start))
    if valid.any():
        assert valid[got].all()
        # Distinct points give distinct picks up to the number of valid points.
        n_distinct = min(num_samples, int(valid.sum()))
        if min_pairwise_sq_dist(points[valid]) > 0:
            assert len(set(got[:n_distinct].tolist())) == n_distinct


def test_fps_start_index_and_fewer_valid_points():
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    valid = np.zeros(10, bool)
    valid[[2, 5, 7]] = True
    # start 0 is invalid -> first valid point (2); then farthest (7), then 5; then cycle.
    got = np.asarray(farthest_point_sampling(jnp.asarray(points), jnp.asarray(valid), 7, 0))
    np.testing.assert_array_equal(got, [2, 7, 5, 2, 7, 5, 2])
    got = np.asarray(farthest_point_sampling(jnp.asarray(points), jnp.asarray(valid), 3, 5))
    np.testing.assert_array_equal(got, [5, 2, 7])


def ball_query_reference(points, valid, centres, radius, k):
    """Brute force: sort every point by distance, keep the valid ones within radius."""
    index_sets, masks = [], []
    for centre in centres:
        diff = points - centre
        dist = np.sum(diff * diff, axis=-1, dtype=np.float32)
        order = np.argsort(dist, kind="stable")
        found = [i for i in order if valid[i] and dist[i] <= np.float32(radius) ** 2][:k]
        index_sets.append(set(found))
        masks.append(np.arange(k) < len(found))
    return index_sets, np.array(masks)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ball_query_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, (40, 3)).astype(np.float32)
    valid = rng.random(40) < 0.7
    centres = np.concatenate([points[:6], rng.uniform(-1.5, 1.5, (6, 3))]).astype(np.float32)
    radius, k = 0.6, 6
    indices, mask = ball_query_jit(jnp.asarray(points), jnp.asarray(valid), centres, radius, k)
    indices, mask = np.asarray(indices), np.asarray(mask)
    ref_sets, ref_mask = ball_query_reference(points, valid, centres, radius, k)
    np.testing.assert_array_equal(mask, ref_mask)
    assert mask.sum() > 0 and (~mask).sum() > 0  # both cases exercised
    for row in range(len(centres)):
        assert set(indices[row][mask[row]].tolist()) == ref_sets[row]
        if mask[row].any():  # padding repeats the first (nearest) found index
            assert (indices[row][~mask[row]] == indices[row][0]).all()
        assert ((indices[row] >= 0) & (indices[row] < 40)).all()
    # A centre that is a valid point finds itself first.
    for row in np.flatnonzero(valid[:6]):
        assert mask[row, 0] and indices[row, 0] == row


def random_cloud(seed, n=TINY.num_points, invalid=5):
    key_points, key_scale = jax.random.split(jax.random.PRNGKey(seed))
    points = jax.random.normal(key_points, (n, 3)) * jax.random.uniform(
        key_scale, (3,), minval=1.0, maxval=2.0
    )
    valid = jnp.arange(n) < n - invalid
    return points, valid


@pytest.fixture(scope="module")
def tiny_params():
    return init_encoder(TINY, seed=0)


def test_embedding_shape_norm_and_invalid_points_ignored(tiny_params):
    points, valid = random_cloud(0)
    emb = encode(tiny_params, TINY, points, valid)
    assert emb.shape == (TINY.embed_dim,)
    np.testing.assert_allclose(jnp.linalg.norm(emb), 1.0, atol=1e-5)
    moved_invalid = jnp.where(valid[:, None], points, 1e3)
    np.testing.assert_allclose(encode(tiny_params, TINY, moved_invalid, valid), emb, atol=1e-6)
    empty = encode(tiny_params, TINY, points, jnp.zeros_like(valid))
    assert np.isfinite(np.asarray(empty)).all()
    with pytest.raises(ValueError, match="resample_points"):
        encode(tiny_params, TINY, points[:10], valid[:10])


def test_embedding_translation_invariant_but_scale_sensitive(tiny_params):
    points, valid = random_cloud(1)
    emb = encode(tiny_params, TINY, points, valid)
    shifted = encode(tiny_params, TINY, points + jnp.array([3.0, -2.0, 1.5]), valid)
    np.testing.assert_allclose(shifted, emb, atol=1e-4)
    scaled = encode(tiny_params, TINY, points * 3.0, valid)
    assert np.abs(np.asarray(scaled - emb)).max() > 1e-3
    # Scaling changes only the log-scale feature: the normalised cloud is the same.
    np.testing.assert_allclose(
        pointnet2.normalise_cloud(points * 3.0, valid)[0],
        pointnet2.normalise_cloud(points, valid)[0],
        atol=1e-5,
    )


def test_batch_matches_one_by_one(tiny_params):
    clouds = [random_cloud(seed) for seed in range(4)]
    points = jnp.stack([c[0] for c in clouds])
    valid = jnp.stack([c[1] for c in clouds]).at[2, 10:].set(False)
    batch = encode_batch(tiny_params, TINY, points, valid)
    assert batch.shape == (4, TINY.embed_dim)
    for i in range(4):
        np.testing.assert_allclose(
            batch[i], encode(tiny_params, TINY, points[i], valid[i]), atol=1e-5
        )


def test_encode_batch_traces_once_per_batch_shape(tiny_params, monkeypatch):
    traces = []
    original = pointnet2._encode_one

    def counting(*args):
        traces.append(1)
        return original(*args)

    monkeypatch.setattr(pointnet2, "_encode_one", counting)
    # Batch sizes 5 and 6 are used by no other test, so encode_batch has not seen them.
    for seed in range(3):  # new values and masks, same shape: no retrace
        points = jax.random.normal(jax.random.PRNGKey(seed), (5, TINY.num_points, 3))
        valid = jax.random.uniform(jax.random.PRNGKey(seed + 7), (5, TINY.num_points)) < 0.8
        encode_batch(tiny_params, TINY, points, valid).block_until_ready()
    assert len(traces) == 1
    six = jnp.concatenate([points, points[:1]])
    encode_batch(tiny_params, TINY, six, jnp.ones((6, TINY.num_points), bool))
    assert len(traces) == 2  # a new batch size does retrace

    @jax.jit
    @chex.assert_max_traces(n=1)
    def vmapped(params, points, valid):
        return jax.vmap(lambda p, v: original(params, TINY, p, v))(points, valid)

    for seed in range(2):
        vmapped(tiny_params, points + seed, valid)


def test_resample_points_to_fixed_size():
    rng = np.random.default_rng(0)
    big = jnp.asarray(rng.normal(size=(100, 4)).astype(np.float32))  # (x, y, z, v)
    out, kept = resample_points(big, jnp.ones(100, bool), 32)
    assert out.shape == (32, 4) and bool(kept.all())
    idx = np.asarray(farthest_point_sampling(big, jnp.ones(100, bool), 32))
    np.testing.assert_array_equal(out, np.asarray(big)[idx])  # all columns gathered
    small_valid = jnp.arange(100) < 10
    out, kept = resample_points(big, small_valid, 32, jax.random.PRNGKey(3))
    assert int(kept.sum()) == 10
    kept_rows = {tuple(r) for r in np.asarray(out)[np.asarray(kept)].tolist()}
    assert kept_rows == {tuple(r) for r in np.asarray(big)[:10].tolist()}
    assert {tuple(r) for r in np.asarray(out).tolist()} == kept_rows  # repeats only


def test_config_round_trip_and_validation():
    config = EncoderConfig()
    assert EncoderConfig.from_dict(config.to_dict()) == config
    assert hash(EncoderConfig.from_dict(TINY.to_dict())) == hash(TINY)
    # The default checkpoint stays well under 2 MB of float32 parameters.
    assert 4 * pointnet2.param_count(config) < 1_000_000
    bad = config.to_dict() | {"extra": 1}
    with pytest.raises(ValueError, match="unknown keys"):
        EncoderConfig.from_dict(bad)
    with pytest.raises(ValueError, match="at most"):
        EncoderConfig(num_points=8)


def test_parameter_gradients_finite_for_sparse_clouds(tiny_params):
    points, _ = random_cloud(2)
    valid = jnp.arange(TINY.num_points) < 3  # fewer valid points than centres: empty groups

    def loss(params):
        return jnp.sum(encode(params, TINY, points, valid) * jnp.arange(TINY.embed_dim))

    grads = jax.grad(loss)(tiny_params)
    leaves = jax.tree.leaves(grads)
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    assert any(np.abs(np.asarray(g)).max() > 0 for g in leaves)
