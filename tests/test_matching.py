"""Assignment solvers against scipy's linear_sum_assignment, and the pair weights."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from cavr_jax.matching import assign, matching_weights

SHAPES = [(6, 6), (4, 7), (7, 4)]
_SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.lru_cache(maxsize=None)
def _solver(method, batched=False, **opts):
    fn = functools.partial(assign, method=method, **opts)
    return jax.jit(jax.vmap(fn) if batched else fn)


def _problem(seed, shape, tied, p_valid):
    rng = np.random.default_rng(seed)
    r, c = shape
    if tied:
        w = rng.integers(-1, 2, (r, c)).astype(np.float32)
    else:
        w = rng.uniform(-2, 2, (r, c)).astype(np.float32)
    rv = rng.random(r) < p_valid
    cv = rng.random(c) < p_valid
    w[~rv] = np.nan  # entries of invalid rows/cols must be ignored, whatever they hold
    w[:, ~cv] = 1e6
    return w, rv, cv


def _optimum(w, rv, cv):
    """scipy total on the valid sub-matrix, and the number of pairs it uses."""
    sub = w[np.ix_(np.flatnonzero(rv), np.flatnonzero(cv))].astype(np.float64)
    if sub.size == 0:
        return 0.0, 0
    i, j = linear_sum_assignment(sub, maximize=True)
    return float(sub[i, j].sum()), len(i)


def _check_valid(r2c, w, rv, cv):
    """One-to-one, valid rows to valid cols only; returns (total weight, pairs)."""
    r2c = np.asarray(r2c)
    assert r2c.dtype == np.int32 and r2c.shape == (w.shape[0],)
    m = r2c >= 0
    cols = r2c[m]
    assert len(set(cols.tolist())) == len(cols)
    assert rv[m].all() and (cols < w.shape[1]).all() and cv[cols].all()
    assert (r2c[~m] == -1).all()
    return float(w[np.flatnonzero(m), cols].astype(np.float64).sum()), int(m.sum())


def _run(method, w, rv, cv, min_weight=-np.inf, **opts):
    return _solver(method, **opts)(
        jnp.asarray(w), jnp.asarray(rv), jnp.asarray(cv), min_weight=min_weight
    )


@_SETTINGS
@given(
    st.integers(0, 2**31 - 1), st.sampled_from(SHAPES), st.booleans(), st.sampled_from([1.0, 0.7])
)
def test_hungarian_equals_scipy_total(seed, shape, tied, p_valid):
    w, rv, cv = _problem(seed, shape, tied, p_valid)
    total, pairs = _check_valid(_run("hungarian", w, rv, cv), w, rv, cv)
    ref_total, ref_pairs = _optimum(w, rv, cv)
    assert pairs == ref_pairs  # maximum cardinality on the valid sub-matrix
    assert total == pytest.approx(ref_total, abs=1e-4)


@pytest.mark.parametrize("method", ["hungarian", "sinkhorn", "auction"])
def test_all_invalid_and_empty(method):
    w = np.ones((6, 6), np.float32)
    for rv, cv in [(np.zeros(6, bool), np.ones(6, bool)), (np.ones(6, bool), np.zeros(6, bool))]:
        assert (np.asarray(_run(method, w, rv, cv)) == -1).all()
    empty = assign(jnp.zeros((0, 3)), jnp.zeros(0, bool), jnp.ones(3, bool), method=method)
    assert empty.shape == (0,)


def test_min_weight_drops_only_light_pairs():
    rng = np.random.default_rng(11)
    w = rng.uniform(-2, 2, (6, 6)).astype(np.float32)
    rv = cv = np.ones(6, bool)
    i, j = linear_sum_assignment(w, maximize=True)
    for t in [-np.inf, -0.5, 0.0, 0.7, 5.0]:
        out = np.asarray(_run("hungarian", w, rv, cv, min_weight=t))
        ref = np.full(6, -1)
        keep = w[i, j] >= t
        ref[i[keep]] = j[keep]
        np.testing.assert_array_equal(out, ref)
    # The threshold is traced: one vmapped call over several thresholds.
    ts = jnp.asarray([-1.0, 0.0, 1.0], jnp.float32)
    batch = jax.vmap(lambda t: assign(jnp.asarray(w), rv, cv, min_weight=t))(ts)
    for k, t in enumerate(np.asarray(ts)):
        assert (np.asarray(batch[k]) >= 0).sum() == (w[i, j] >= t).sum()


def _separated(seed, shape):
    """A planted assignment of weight 1 among noise in [0, 0.3]: the unique optimum."""
    rng = np.random.default_rng(seed)
    r, c = shape
    w = rng.uniform(0, 0.3, (r, c)).astype(np.float32)
    k = min(r, c)
    rows, cols = rng.permutation(r)[:k], rng.permutation(c)[:k]
    w[rows, cols] = 1.0
    ref = np.full(r, -1)
    ref[rows] = cols
    return w, ref


@pytest.mark.parametrize("method", ["sinkhorn", "auction"])
@_SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from(SHAPES))
def test_approximate_methods_recover_separated_optimum(method, seed, shape):
    w, ref = _separated(seed, shape)
    ones_r, ones_c = np.ones(shape[0], bool), np.ones(shape[1], bool)
    np.testing.assert_array_equal(np.asarray(_run(method, w, ones_r, ones_c)), ref)


@pytest.mark.parametrize("method", ["sinkhorn", "auction"])
@_SETTINGS
@given(
    st.integers(0, 2**31 - 1), st.sampled_from(SHAPES), st.booleans(), st.sampled_from([1.0, 0.7])
)
def test_approximate_methods_give_max_cardinality_one_to_one(method, seed, shape, tied, p_valid):
    w, rv, cv = _problem(seed, shape, tied, p_valid)
    total, pairs = _check_valid(_run(method, w, rv, cv), w, rv, cv)
    ref_total, ref_pairs = _optimum(w, rv, cv)
    assert pairs == ref_pairs
    assert total <= ref_total + 1e-4
    if method == "auction":
        # epsilon-complementary slackness: gap <= n * eps_end = 1e-4 * (weight range).
        assert total >= ref_total - 1e-4 * 4 - 1e-4


def test_bare_sinkhorn_rounding_is_still_one_to_one():
    w, rv, cv = _problem(3, (6, 6), True, 1.0)
    _check_valid(_run("sinkhorn", w, rv, cv, swaps=0), w, rv, cv)


@pytest.mark.parametrize("method", ["hungarian", "sinkhorn", "auction"])
def test_vmap_over_batch_of_problems(method):
    batch = 8
    probs = [_problem(100 + b, (6, 6), b % 2 == 0, 0.8) for b in range(batch)]
    probs[-1] = (_separated(7, (6, 6))[0], np.ones(6, bool), np.ones(6, bool))
    w = np.stack([p[0] for p in probs])
    rv = np.stack([p[1] for p in probs])
    cv = np.stack([p[2] for p in probs])
    thr = np.full(batch, -np.inf, np.float32)
    thr[-1] = 0.5  # per-problem thresholds in the same call
    out = np.asarray(_solver(method, batched=True)(w, rv, cv, min_weight=thr))
    for b in range(batch):
        total, pairs = _check_valid(out[b], w[b], rv[b], cv[b])
        if b < batch - 1:
            ref_total, ref_pairs = _optimum(w[b], rv[b], cv[b])
            assert pairs == ref_pairs
            if method == "hungarian":
                assert total == pytest.approx(ref_total, abs=1e-4)
    np.testing.assert_array_equal(out[-1], _separated(7, (6, 6))[1])


def _np_cos(a, b):
    na = np.linalg.norm(a, axis=1, keepdims=True)
    nb = np.linalg.norm(b, axis=1, keepdims=True)
    return (a / np.where(na > 0, na, 1)) @ (b / np.where(nb > 0, nb, 1)).T


def test_matching_weights_modes():
    rng = np.random.default_rng(4)
    gm, gp = rng.normal(size=(3, 5)), rng.normal(size=(4, 5))
    vm, vp = rng.normal(size=(3, 7)), rng.normal(size=(4, 7))
    gm[1] = 0.0  # zero vector: cosine 0, not NaN
    vp[2] = 0.0
    args = [jnp.asarray(x, jnp.float32) for x in (gm, gp, vm, vp)]
    expect = {
        "uniform": np.ones((3, 4)),
        "visual": _np_cos(vm, vp),
        "geometric": _np_cos(gm, gp),
        "both": _np_cos(gm, gp) + _np_cos(vm, vp),
    }
    for mode, ref in expect.items():
        out = np.asarray(matching_weights(*args, mode))
        assert out.shape == (3, 4) and np.isfinite(out).all()
        np.testing.assert_allclose(out, ref, atol=1e-5)
    assert (np.asarray(matching_weights(*args, "geometric"))[1] == 0).all()


def test_unknown_names_raise():
    w = jnp.ones((2, 2))
    with pytest.raises(ValueError, match="greedy.*hungarian, sinkhorn, auction"):
        assign(w, jnp.ones(2, bool), jnp.ones(2, bool), method="greedy")
    with pytest.raises(ValueError, match="iters"):
        assign(w, jnp.ones(2, bool), jnp.ones(2, bool), method="auction", iters=3)
    with pytest.raises(ValueError, match="colour.*uniform, visual, geometric, both"):
        matching_weights(w, w, w, w, "colour")


def test_indexed_weight_modes_equal_static_modes(rng):
    from cavr_jax.matching import MODES, matching_weights, matching_weights_indexed

    gm, gp = rng.normal(size=(3, 5)), rng.normal(size=(4, 5))
    vm, vp = rng.normal(size=(3, 6)), rng.normal(size=(4, 6))
    for i, mode in enumerate(MODES):
        np.testing.assert_allclose(matching_weights_indexed(gm, gp, vm, vp, i),
                                   matching_weights(gm, gp, vm, vp, mode), rtol=1e-6)
