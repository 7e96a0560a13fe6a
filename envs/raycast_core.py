"""The nearest-hit search of the fast ray caster: which geom each ray hits first, and where.

Rays are given in separable form: ray(p) = sum_b terms[b](p) * basis[b], with ``terms``
three arrays broadcastable to the pixel shape (for a pinhole grid: column offset, row offset
and focal length) and ``basis`` (3, 3) world vectors. In the frame of geom k the direction is
``sum_b terms[b] * A[k, b]`` with ``A[k] = basis @ R_k`` computed once per geom and frame.

Per geom type, the candidate geoms are either all of that type or, when the table gives a
``capacity`` for the type, the first ``capacity`` visible ones (visible first, stable order),
so a room whose template holds many parked geoms tests only the ones it shows. Two searches:

- ``chunk="fused"`` (what ``"auto"`` picks on GPU): one reduction over a type's candidates. Each (geom,
  pixel) distance is packed with the candidate's index into one int32 key (the distance's
  float bits with the low ``ceil(log2 K)`` bits replaced by the index; for t >= 0 the float
  order is the integer order), and ``min`` over geoms is a single fusible reduction: the
  ``(geoms, pixels)`` distances are never written to memory. The winner's distance is then
  recomputed exactly (one test per pixel), so depth is exact; only two surfaces closer than
  about ``2^-15`` relative (``2^-14`` for more than 128 candidates) may swap their order.
- ``chunk=int`` or ``None`` (``"auto"`` on CPU picks 1): ``lax.scan`` over chunks of geoms carrying the running
  ``(t, id)`` per pixel (``None``: one broadcast per type); exact ``argmin`` semantics.

Ties between types go to the type tested first (plane, sphere, capsule, box).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from envs.raytests import HIT, SPHERE, SUPPORTED_TYPES

FUSED_MAX = 256  # candidates per packed reduction (8 index bits)
_NO_HIT = np.int32(np.iinfo(np.int32).max)


def _candidates(table, visible, typ):
    """(ids, n): candidate geom ids of type `typ` (traced or static) and their count."""
    idx = np.nonzero(table.types == typ)[0]
    cap = None if table.capacity is None else int(table.capacity[SUPPORTED_TYPES.index(typ)])
    if idx.size == 0 or cap == 0:
        return None, 0
    if cap is None or cap >= idx.size:
        return jnp.asarray(idx, jnp.int32), idx.size
    order = jnp.argsort(~visible[idx], stable=True)[:cap]  # visible first
    return jnp.asarray(idx, jnp.int32)[order], cap


def _dirs(terms, a_k, bshape):
    """Local direction components (3 arrays) from per-geom coefficients a_k (K, 3, 3)."""
    return tuple(
        (terms[0] * a_k[:, 0, a].reshape(bshape) + terms[2] * a_k[:, 2, a].reshape(bshape))
        + terms[1] * a_k[:, 1, a].reshape(bshape)
        for a in range(3)
    )


def _pixel_dirs(terms, a_p):
    """Local direction components at each pixel from per-pixel coefficients a_p (*pix, 3, 3)."""
    return tuple((terms[0] * a_p[..., 0, a] + terms[2] * a_p[..., 2, a]) + terms[1] * a_p[..., 1, a]
                 for a in range(3))


def _fused_min(typ, o, a, s, vis, terms, norm2, pix_shape):
    """Nearest candidate per pixel by one packed-key min reduction: (t (pix), k (pix))."""
    k_n = o.shape[0]
    bits = max(1, int(np.ceil(np.log2(k_n))))
    mask = np.int32((1 << bits) - 1)
    bshape = (-1,) + (1,) * len(pix_shape)
    split = lambda x: tuple(x[:, i].reshape(bshape) for i in range(3))
    t = HIT[typ](split(o), _dirs(terms, a, bshape), split(s), norm2)
    t = jnp.where(vis.reshape(bshape), t, jnp.inf) + 0.0  # +0.0: no -0.0 (negative as int)
    key = (lax.bitcast_convert_type(t, jnp.int32) & ~mask) | jnp.arange(
        k_n, dtype=jnp.int32).reshape(bshape)
    key = jnp.min(jnp.where(jnp.isinf(t), _NO_HIT, key), axis=0)
    hit = key != _NO_HIT
    k = jnp.where(hit, key & mask, 0)
    # exact distance of the winner: one test per pixel with its gathered parameters
    pick = lambda x: tuple(x[:, i][k] for i in range(3))
    t_w = HIT[typ](pick(o), _pixel_dirs(terms, a[k]), pick(s), norm2)
    return jnp.where(hit, t_w, jnp.inf), k


def nearest(geom_xpos, geom_xmat, table, origin, basis, terms, norm2, pix_shape, chunk):
    """Nearest visible geom per ray, in units of the (unnormalised) ray directions.

    Args:
      geom_xpos: (G, 3); geom_xmat: (G, 3, 3) or (G, 9) world poses.
      table: GeomTable of one room.
      origin: (3,) ray origin; basis: (3, 3) world vectors; terms: 3 arrays broadcastable to
        ``pix_shape`` (see the module docstring); norm2: squared ray length, broadcastable.
      chunk: "fused", an int (geoms per scan step), None (one broadcast per type) or "auto"
        ("fused" on GPU, 1 on CPU).

    Returns:
      (t pix_shape float32, inf on a miss; geom id pix_shape int32, -1 on a miss).
    """
    if chunk == "auto":  # measured: the packed reduction wins on GPU, a plain scan on CPU
        chunk = "fused" if jax.default_backend() == "gpu" else 1
    pos = jnp.asarray(geom_xpos, jnp.float32)
    rot = jnp.asarray(geom_xmat, jnp.float32).reshape(-1, 3, 3)
    basis = jnp.asarray(basis, jnp.float32)
    visible = table.active & (table.rgba[:, 3] != 0)
    o_world = jnp.asarray(origin, jnp.float32) - pos
    t_best = jnp.full(pix_shape, jnp.inf, jnp.float32)
    id_best = jnp.full(pix_shape, -1, jnp.int32)
    bshape = (-1,) + (1,) * len(pix_shape)
    for typ in SUPPORTED_TYPES:
        ids, n = _candidates(table, visible, typ)
        if n == 0:
            continue
        r = rot[ids]
        if typ == SPHERE:  # spheres need no rotation: world frame
            o_g, a_g = o_world[ids], jnp.broadcast_to(basis, (n, 3, 3))
        else:
            o_g = jnp.einsum("kcl,kc->kl", r, o_world[ids])  # world->local, once per frame
            a_g = jnp.einsum("bc,kcl->kbl", basis, r)
        s_g, v_g = table.size[ids], visible[ids]
        if chunk == "fused":
            for c0 in range(0, n, FUSED_MAX):
                sl = slice(c0, min(n, c0 + FUSED_MAX))
                t, k = _fused_min(typ, o_g[sl], a_g[sl], s_g[sl], v_g[sl], terms, norm2,
                                  pix_shape)
                better = t < t_best
                t_best = jnp.where(better, t, t_best)
                id_best = jnp.where(better, ids[sl][k], id_best)
            continue
        k = n if chunk is None else min(int(chunk), n)
        n_chunks = -(-n // k)
        pad = n_chunks * k - n
        padded = lambda x, pad=pad: jnp.concatenate([x, jnp.repeat(x[:1], pad, 0)]) if pad else x
        xs = (padded(ids).reshape(n_chunks, k), padded(o_g).reshape(n_chunks, k, 3),
              padded(a_g).reshape(n_chunks, k, 3, 3), padded(s_g).reshape(n_chunks, k, 3),
              (padded(v_g) & (jnp.arange(n_chunks * k) < n)).reshape(n_chunks, k))

        def body(carry, x, typ=typ):
            t_run, id_run = carry
            gid, o, a, s, vis = x
            split = lambda y: tuple(y[:, i].reshape(bshape) for i in range(3))
            t = HIT[typ](split(o), _dirs(terms, a, bshape), split(s), norm2)
            t = jnp.where(vis.reshape(bshape), t, jnp.inf)
            kmin = jnp.argmin(t, axis=0)
            tmin = jnp.min(t, axis=0)
            better = tmin < t_run
            return (jnp.where(better, tmin, t_run), jnp.where(better, gid[kmin], id_run)), None

        if n_chunks == 1:
            (t_best, id_best), _ = body((t_best, id_best), jax.tree.map(lambda y: y[0], xs))
        else:
            (t_best, id_best), _ = lax.scan(body, (t_best, id_best), xs)
    return t_best, id_best
