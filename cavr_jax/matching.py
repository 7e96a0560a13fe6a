"""Maximum-weight bipartite matching of moved to protruding entities, and its weights.

Step 3 of the method (ARCHITECTURE.md): every (moved, protruding) pair of entities gets a weight
(:func:`matching_weights`), and :func:`assign` solves the maximum-weight assignment on the valid
sub-matrix, like ``scipy.optimize.linear_sum_assignment(w[rows][:, cols], maximize=True)``: as
many pairs as the smaller side has valid entities, with the largest total weight. Pairs whose
weight is below ``min_weight`` (traced) are then left unmatched.

Methods (static):

- ``hungarian``: exact, ``optax.assignment.hungarian_algorithm`` on a padded matrix.
- ``sinkhorn``: entropic optimal transport in log space with a decreasing temperature, fixed
  iterations, then a conflict-free greedy rounding of the transport plan.
- ``auction``: Bertsekas forward (Jacobi) auction with epsilon scaling, bounded rounds, and a
  greedy completion if the bound is hit.

All work on one problem; batch with ``jax.vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

__all__ = ["METHODS", "MODES", "assign", "cosine_matrix", "matching_weights"]

METHODS = ("hungarian", "sinkhorn", "auction")
MODES = ("uniform", "visual", "geometric", "both")
_OPTS = {
    "hungarian": {},
    "sinkhorn": {"iters": 200, "tau_start": 0.5, "tau_end": 0.002, "swaps": None},
    "auction": {"eps_start": 0.25, "eps_end": 1e-4, "theta": 0.2, "max_rounds": 4000},
}
_NEG = -1e30


def cosine_matrix(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cosine similarities of rows, 0 where either vector is zero.

    Args:
      a: (K_a, F) vectors.
      b: (K_b, F) vectors.

    Returns:
      (K_a, K_b) float32 cosines in [-1, 1].
    """
    a = a.astype(jnp.float32)
    b = b.astype(jnp.float32)
    na = jnp.sqrt(jnp.sum(a * a, axis=-1, keepdims=True))
    nb = jnp.sqrt(jnp.sum(b * b, axis=-1, keepdims=True))
    a = a / jnp.where(na > 0, na, 1.0)
    b = b / jnp.where(nb > 0, nb, 1.0)
    return jnp.clip(jnp.matmul(a, b.T, precision="highest"), -1.0, 1.0)


def matching_weights(
    geo_m: jax.Array, geo_p: jax.Array, vis_m: jax.Array, vis_p: jax.Array, mode: str
) -> jax.Array:
    """Pair weights between moved (m) and protruding (p) entities.

    Args:
      geo_m: (K_m, F_g) geometric embeddings of the moved entities.
      geo_p: (K_p, F_g) geometric embeddings of the protruding entities.
      vis_m: (K_m, F_v) mean visual features of the moved entities.
      vis_p: (K_p, F_v) mean visual features of the protruding entities.
      mode: static, ``uniform`` (ones), ``visual`` (cos vis), ``geometric`` (cos geo) or
        ``both`` (cos geo + cos vis).

    Returns:
      (K_m, K_p) float32 weights.
    """
    if mode not in MODES:
        raise ValueError(f"unknown matching weight mode {mode!r}; allowed: {', '.join(MODES)}")
    shape = (geo_m.shape[0], geo_p.shape[0])
    if mode == "uniform":
        return jnp.ones(shape, jnp.float32)
    if mode == "visual":
        return cosine_matrix(vis_m, vis_p)
    if mode == "geometric":
        return cosine_matrix(geo_m, geo_p)
    return cosine_matrix(geo_m, geo_p) + cosine_matrix(vis_m, vis_p)


def matching_weights_indexed(
    geo_m: jax.Array, geo_p: jax.Array, vis_m: jax.Array, vis_p: jax.Array, mode_index
) -> jax.Array:
    """:func:`matching_weights` with a traced mode, ``MODES[mode_index]`` (an ablation over the
    weight modes then runs as one vmapped program)."""
    geo = cosine_matrix(geo_m, geo_p)
    vis = cosine_matrix(vis_m, vis_p)
    stack = jnp.stack([jnp.ones_like(geo), vis, geo, geo + vis])
    return stack[jnp.clip(jnp.asarray(mode_index, jnp.int32), 0, len(MODES) - 1)]


def _prepare(weights, row_valid, col_valid):
    """Masks, valid weights set to 0 elsewhere, and the valid weight range (>= tiny)."""
    w = jnp.asarray(weights, jnp.float32)
    rv = jnp.asarray(row_valid, bool)
    cv = jnp.asarray(col_valid, bool)
    pair = rv[:, None] & cv[None, :]
    w = jnp.where(pair, w, 0.0)
    wmax = jnp.max(jnp.where(pair, w, -jnp.inf), initial=-jnp.inf)
    wmin = jnp.min(jnp.where(pair, w, jnp.inf), initial=jnp.inf)
    wmin = jnp.where(jnp.any(pair), wmin, 0.0)
    span = jnp.where(jnp.any(pair), wmax - wmin, 0.0)
    scale = jnp.maximum(span, 1e-6 * jnp.maximum(jnp.abs(wmin), 1.0))
    return w, pair, wmin, scale


def _hungarian(w, pair, wmin, scale):
    """Exact assignment; pairs touching an invalid row/col cost 0, valid pairs cost <= -1.

    Every valid cost is strictly below the constant padding cost, so a swap argument shows the
    optimum has the most valid pairs possible; among those the constant shift changes nothing.
    """
    del scale
    cost = jnp.where(pair, -(w - wmin) - 1.0, 0.0)
    rows, cols = optax.assignment.hungarian_algorithm(cost)
    out = jnp.full((w.shape[0] + 1,), -1, jnp.int32)
    ok = pair[rows, cols]
    out = out.at[jnp.where(ok, rows, w.shape[0])].set(cols.astype(jnp.int32))
    return out[:-1]


def _greedy(score, pair, row_to_col=None):
    """Conflict-free greedy rounding: repeatedly take the best remaining valid pair."""
    r, c = score.shape
    if row_to_col is None:
        row_to_col = jnp.full((r,), -1, jnp.int32)
    col_used = jnp.zeros((c + 1,), bool).at[jnp.where(row_to_col >= 0, row_to_col, c)].set(True)
    col_used = col_used[:c]

    def body(_, state):
        r2c, cused = state
        free = pair & (r2c < 0)[:, None] & ~cused[None, :]
        flat = jnp.argmax(jnp.where(free, score, -jnp.inf).ravel())
        i, j = flat // c, flat % c
        take = free[i, j]
        r2c = r2c.at[i].set(jnp.where(take, j, r2c[i]).astype(jnp.int32))
        cused = cused.at[j].set(cused[j] | take)
        return r2c, cused

    row_to_col, _ = jax.lax.fori_loop(0, min(r, c), body, (row_to_col, col_used))
    return row_to_col


def _square(w, pair, wmin, scale, shift):
    """(n, n) benefits, n = max(R, C): valid pairs (w - wmin) / scale + shift, padding 0."""
    r, c = w.shape
    n = max(r, c)
    ben = jnp.where(pair, (w - wmin) / scale + shift, 0.0)
    return jnp.zeros((n, n), jnp.float32).at[:r, :c].set(ben)


def _two_opt(ben, pair, row_to_col, steps):
    """Best-improvement pairwise column swaps on the square padding, ``steps`` times.

    Valid benefits lie in [2, 3] and padding is 0, so no improving swap loses a valid pair.
    """
    r, c = pair.shape
    n = ben.shape[0]
    rows = jnp.arange(n)
    r2c = jnp.full((n,), -1, jnp.int32).at[:r].set(row_to_col)
    used = jnp.zeros((n + 1,), bool).at[jnp.where(r2c >= 0, r2c, n)].set(True)[:n]
    free_cols = jnp.argsort(used, stable=True).astype(jnp.int32)  # free columns first
    slot = jnp.cumsum(r2c < 0) - 1
    perm = jnp.where(r2c >= 0, r2c, free_cols[jnp.clip(slot, 0, n - 1)])

    def body(_, perm):
        cur = ben[rows, perm]
        cross = ben[:, perm]  # cross[i, k] = ben[i, perm[k]]
        gain = cross + cross.T - cur[:, None] - cur[None, :]
        flat = jnp.argmax(gain.ravel())
        i, k = flat // n, flat % n
        do = gain[i, k] > 1e-6
        pi, pk = perm[i], perm[k]
        return perm.at[i].set(jnp.where(do, pk, pi)).at[k].set(jnp.where(do, pi, pk))

    perm = jax.lax.fori_loop(0, steps, body, perm)[:r]
    ok = (perm < c) & pair[jnp.arange(r), jnp.minimum(perm, c - 1)]
    return jnp.where(ok, perm, -1).astype(jnp.int32)


def _sinkhorn(w, pair, wmin, scale, iters, tau_start, tau_end, swaps):
    """Balanced entropic OT with a dummy row and column absorbing the surplus mass.

    The plan is rounded greedily (largest entry first, conflict-free), then ``swaps`` steps of
    pairwise-swap improvement fix what rounding a fractional plan (tied optima) gets wrong.
    """
    r, c = w.shape
    rv, cv = jnp.any(pair, axis=1), jnp.any(pair, axis=0)
    nr, nc = jnp.sum(rv), jnp.sum(cv)
    # Extended (r+1, c+1) problem: dummies take the unmatched side's surplus at weight 0.
    wn = (w - wmin) / scale
    we = jnp.zeros((r + 1, c + 1), jnp.float32).at[:r, :c].set(wn)
    allowed = jnp.zeros((r + 1, c + 1), bool).at[:r, :c].set(pair)
    allowed = allowed.at[r, :c].set(cv).at[:r, c].set(rv)
    a = jnp.concatenate([rv.astype(jnp.float32), jnp.maximum(nc - nr, 0)[None].astype(jnp.float32)])
    b = jnp.concatenate([cv.astype(jnp.float32), jnp.maximum(nr - nc, 0)[None].astype(jnp.float32)])
    la = jnp.where(a > 0, jnp.log(jnp.maximum(a, 1e-30)), _NEG)
    lb = jnp.where(b > 0, jnp.log(jnp.maximum(b, 1e-30)), _NEG)
    wk = jnp.where(allowed, we, _NEG)

    def lse(x, axis):
        m = jnp.max(x, axis=axis, keepdims=True)
        return jnp.squeeze(m, axis) + jnp.log(jnp.sum(jnp.exp(x - m), axis=axis))

    ratio = (tau_end / tau_start) ** (1.0 / max(iters - 1, 1))

    def body(k, fg):
        f, g = fg
        tau = tau_start * ratio ** jnp.minimum(k, iters - 1).astype(jnp.float32)
        f = tau * (la - lse((g[None, :] + wk) / tau, 1))
        f = jnp.where(a > 0, f, _NEG)
        g = tau * (lb - lse((f[:, None] + wk) / tau, 0))
        g = jnp.where(b > 0, g, _NEG)
        return f, g

    f0 = jnp.zeros((r + 1,), jnp.float32)
    g0 = jnp.zeros((c + 1,), jnp.float32)
    f, g = jax.lax.fori_loop(0, iters, body, (f0, g0))
    logp = (f[:r, None] + g[None, :c] + wk[:r, :c]) / tau_end
    # Round on the plan; ties in the plan are broken by the weight itself.
    score = jnp.where(pair, logp + 1e-3 * wn, -jnp.inf)
    r2c = _greedy(score, pair)
    if swaps:
        r2c = _two_opt(_square(w, pair, wmin, scale, 2.0), pair, r2c, swaps)
    return r2c


def _auction(w, pair, wmin, scale, eps_start, eps_end, theta, max_rounds):
    """Forward auction on the square (n, n) padding, valid weights >= 1, padding weight 0.

    The larger side bids (a wide problem is transposed): identical all-zero dummy bidders
    collide in Jacobi rounds, and measured rounds are about halved this way.
    """
    r, c = w.shape
    n = max(r, c)
    ben = _square(w, pair, wmin, scale, 1.0)
    wide = r < c
    if wide:
        ben = ben.T
    eps_end = jnp.asarray(eps_end, jnp.float32) / n

    def bid_round(price, owner, eps):
        obj = (
            jnp.full((n + 1,), -1, jnp.int32)
            .at[jnp.where(owner >= 0, owner, n)]
            .set(jnp.arange(n, dtype=jnp.int32))[:n]
        )  # row -> col
        value = ben - price[None, :]
        best = jnp.argmax(value, axis=1)
        v1 = jnp.max(value, axis=1)
        v2 = jnp.max(jnp.where(jnp.arange(n)[None, :] == best[:, None], -jnp.inf, value), axis=1)
        v2 = jnp.where(jnp.isfinite(v2), v2, v1)
        bid = price[best] + v1 - v2 + eps
        bidder = obj < 0
        bids = jnp.where(
            bidder[:, None] & (jnp.arange(n)[None, :] == best[:, None]), bid[:, None], -jnp.inf
        )
        top = jnp.max(bids, axis=0)
        win = jnp.argmax(bids, axis=0).astype(jnp.int32)
        got = jnp.isfinite(top)
        return jnp.where(got, top, price), jnp.where(got, win, owner)

    def cond(s):
        _, owner, eps, k = s
        return (k < max_rounds) & ~(jnp.all(owner >= 0) & (eps <= eps_end))

    def body(s):
        price, owner, eps, k = s
        done = jnp.all(owner >= 0)
        # Phase over: lower epsilon, keep prices, restart bidding from an empty assignment.
        new_eps = jnp.maximum(eps * theta, eps_end)
        p2, o2 = bid_round(price, owner, eps)
        price = jnp.where(done, price, p2)
        owner = jnp.where(done, jnp.full_like(owner, -1), o2)
        return price, owner, jnp.where(done, new_eps, eps), k + 1

    s0 = (
        jnp.zeros((n,), jnp.float32),
        jnp.full((n,), -1, jnp.int32),
        jnp.asarray(eps_start, jnp.float32),
        jnp.asarray(0, jnp.int32),
    )
    _, owner, _, _ = jax.lax.while_loop(cond, body, s0)  # owner: object -> bidder
    if wide:
        r2c = owner[:r]
    else:
        r2c = (
            jnp.full((n + 1,), -1, jnp.int32)
            .at[jnp.where(owner >= 0, owner, n)]
            .set(jnp.arange(n, dtype=jnp.int32))[:r]
        )
    r2c = jnp.where((r2c >= 0) & (r2c < c), r2c, -1)
    r2c = jnp.where(r2c >= 0, jnp.where(pair[jnp.arange(r), jnp.maximum(r2c, 0)], r2c, -1), -1)
    # If the round bound was hit, complete greedily (still one-to-one, still max-cardinality).
    return _greedy(w, pair, r2c)


def assign(
    weights: jax.Array,
    row_valid: jax.Array,
    col_valid: jax.Array,
    method: str = "hungarian",
    min_weight: jax.Array | float = -jnp.inf,
    **opts,
) -> jax.Array:
    """Maximum-weight one-to-one assignment of valid rows to valid columns.

    Args:
      weights: (R, C) float weights (entries of invalid rows/cols are ignored).
      row_valid: (R,) bool.
      col_valid: (C,) bool.
      method: static, ``hungarian`` (exact), ``sinkhorn`` or ``auction``.
      min_weight: scalar (traced); matched pairs with weight < min_weight are dropped.
      **opts: static options of the method: sinkhorn ``iters``, ``tau_start``, ``tau_end``
        (temperatures relative to the weight range), ``swaps`` (pairwise-swap steps after the
        rounding; default max(R, C), 0 for the bare rounding); auction ``eps_start``, ``eps_end``
        (relative to the weight range, eps_end further divided by the size), ``theta``,
        ``max_rounds``.

    Returns:
      (R,) int32 column of each row, -1 when unmatched.
    """
    if method not in METHODS:
        raise ValueError(f"unknown assignment method {method!r}; allowed: {', '.join(METHODS)}")
    unknown = sorted(set(opts) - set(_OPTS[method]))
    if unknown:
        allowed = ", ".join(_OPTS[method]) or "none"
        raise ValueError(f"unknown option(s) {unknown} for method {method!r}; allowed: {allowed}")
    o = {**_OPTS[method], **opts}
    w, pair, wmin, scale = _prepare(weights, row_valid, col_valid)
    if w.shape[0] == 0 or w.shape[1] == 0:
        return jnp.full((w.shape[0],), -1, jnp.int32)
    if method == "hungarian":
        r2c = _hungarian(w, pair, wmin, scale)
    elif method == "sinkhorn":
        swaps = max(w.shape) if o["swaps"] is None else int(o["swaps"])
        r2c = _sinkhorn(w, pair, wmin, scale, int(o["iters"]), o["tau_start"], o["tau_end"], swaps)
    else:
        r2c = _auction(
            w, pair, wmin, scale, o["eps_start"], o["eps_end"], o["theta"], int(o["max_rounds"])
        )
    wij = w[jnp.arange(w.shape[0]), jnp.maximum(r2c, 0)]
    keep = (r2c >= 0) & (wij >= jnp.asarray(min_weight, jnp.float32))
    return jnp.where(keep, r2c, -1).astype(jnp.int32)
