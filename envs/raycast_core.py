"""The nearest-hit search of the fast ray caster: which geom each ray hits first, and where.

Rays are given in separable form: ray(p) = sum_b terms[b](p) * basis[b], with ``terms``
three arrays broadcastable to the pixel shape (for a pinhole grid: column offset, row offset
and focal length) and ``basis`` (3, 3) world vectors. In the frame of geom k the direction is
``sum_b terms[b] * A[k, b]`` with ``A[k] = basis R_k`` computed once per geom and frame.

Candidates: per geom type, all geoms of that type or, when the table gives a ``capacity`` for
the type, the first ``capacity`` visible ones (visible first, stable order), so a room whose
template holds many parked geoms tests only the ones it shows. The N candidates of all types
are numbered in type order (plane, sphere, capsule, box) and geom order.

Search: a ``lax.scan`` over chunks of ``chunk`` candidates of one type carries one int32
*key* per pixel: the hit distance's float bits (for t >= 0 the float order is the integer
order) with the low ``b = ceil(log2 N)`` bits replaced by the candidate number, so the
running nearest hit is one integer ``min`` and the carry is 4 bytes a pixel (the previous
float distance + int id carry was bound by that traffic on an H100, see the README). The
distance returned is the key's, rounded to the middle of its bin: within ``2^(b - 24)``
relative of the exact one (``b = 7``: 0.04 mm at 10 m). Two surfaces closer than that may
swap order; exact ties go to the lower candidate number, as ``argmin`` would. (An exact
re-test of each pixel's winner cost 25% more episode compile time on the CPU; dropped.)
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

from envs.raytests import HIT, SPHERE, SUPPORTED_TYPES

NO_HIT = np.int32(np.iinfo(np.int32).max)


def _candidates(table, visible, typ):
    """(ids, n): candidate geom ids of type `typ` and their count."""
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


def pack(t, visible, num, mask):
    """Keys of hit distances `t` (inf: miss) of candidates numbered `num` (broadcastable);
    NO_HIT where the candidate is not visible or missed."""
    t = jnp.where(visible, t, jnp.inf) + 0.0  # +0.0: no -0.0 (negative as an int)
    key = (lax.bitcast_convert_type(t, jnp.int32) & ~mask) | num
    return jnp.where(jnp.isinf(t), NO_HIT, key)


def _keys(typ, o, a, s, vis, num, terms, norm2, bshape, mask):
    """Packed keys (K, *pix) of K candidates numbered `num` (K,)."""
    split = lambda x: tuple(x[:, i].reshape(bshape) for i in range(3))
    t = HIT[typ](split(o), _dirs(terms, a, bshape), split(s), norm2)
    return pack(t, vis.reshape(bshape), num.reshape(bshape), mask)


def nearest(geom_xpos, geom_xmat, table, origin, basis, terms, norm2, pix_shape, chunk=1):
    """Nearest visible geom per ray, in units of the (unnormalised) ray directions.

    Args:
      geom_xpos: (G, 3); geom_xmat: (G, 3, 3) or (G, 9) world poses.
      table: GeomTable of one room.
      origin: (3,) ray origin; basis: (3, 3) world vectors; terms: 3 arrays broadcastable to
        ``pix_shape`` (see the module docstring); norm2: squared ray length, broadcastable.
      chunk: static candidates per scan step (None: a whole type in one broadcast).

    Returns:
      (t pix_shape float32, inf on a miss; geom id pix_shape int32, -1 on a miss).
    """
    bshape = (-1,) + (1,) * len(pix_shape)
    groups, total = candidate_groups(geom_xpos, geom_xmat, table, origin, basis)
    if total == 0:
        return jnp.full(pix_shape, jnp.inf, jnp.float32), jnp.full(pix_shape, -1, jnp.int32)
    mask = key_mask(total)
    key = jnp.full(pix_shape, NO_HIT, jnp.int32)
    for g in groups:
        typ, o_g, a_g, s_g, v_g, first, n = (g[k] for k in ("type", "o", "a", "s", "vis",
                                                             "first", "n"))
        k = n if chunk is None else min(int(chunk), n)
        n_chunks = -(-n // k)
        pad = n_chunks * k - n
        padded = lambda x, pad=pad: jnp.concatenate([x, jnp.repeat(x[:1], pad, 0)]) if pad else x
        num = jnp.arange(first, first + n_chunks * k, dtype=jnp.int32)
        xs = (num.reshape(n_chunks, k), padded(o_g).reshape(n_chunks, k, 3),
              padded(a_g).reshape(n_chunks, k, 3, 3), padded(s_g).reshape(n_chunks, k, 3),
              (padded(v_g) & (jnp.arange(n_chunks * k) < n)).reshape(n_chunks, k))

        def body(carry, x, typ=typ):
            nm, o, a, s, vis = x
            keys = _keys(typ, o, a, s, vis, nm, terms, norm2, bshape, mask)
            return jnp.minimum(carry, keys[0] if keys.shape[0] == 1 else keys.min(0)), None

        if n_chunks == 1:
            key, _ = body(key, tuple(x[0] for x in xs))
        else:
            key, _ = lax.scan(body, key, xs)
    return decode(key, jnp.concatenate([g["ids"] for g in groups]), mask)


def key_mask(total: int) -> np.int32:
    """The candidate-number bits of a key for `total` candidates."""
    return np.int32((1 << max(1, int(np.ceil(np.log2(total))))) - 1)


def decode(key, ids, mask):
    """(t, geom id) of packed keys: the key's distance is the float with the candidate bits
    replaced by the middle of their range (a bin of 2^b ulps never straddles an exponent, so
    this is the bin's midpoint); inf and -1 where nothing was hit."""
    hit = key != NO_HIT
    t = lax.bitcast_convert_type((key & ~mask) | ((mask + 1) >> 1), jnp.float32)
    num = jnp.minimum(key & mask, ids.shape[0] - 1)
    return jnp.where(hit, t, jnp.inf), jnp.where(hit, ids[num], -1)


def candidate_groups(geom_xpos, geom_xmat, table, origin, basis):
    """Per geom type with candidates: a dict of its geom ids (n,), per-frame local origins
    (n, 3), direction coefficients A (n, 3, 3), sizes (n, 3), visibility (n,), the number of
    its first candidate and n; and the total number of candidates."""
    pos = jnp.asarray(geom_xpos, jnp.float32)
    rot = jnp.asarray(geom_xmat, jnp.float32).reshape(-1, 3, 3)
    basis = jnp.asarray(basis, jnp.float32)
    visible = table.active & (table.rgba[:, 3] != 0)
    o_world = jnp.asarray(origin, jnp.float32) - pos
    groups, total = [], 0
    for typ in SUPPORTED_TYPES:
        ids, n = _candidates(table, visible, typ)
        if n == 0:
            continue
        r = rot[ids]
        if typ == SPHERE:  # spheres need no rotation: world frame
            o_g, a_g = o_world[ids], jnp.broadcast_to(basis, (n, 3, 3))
        else:
            # world->local, once per frame
            o_g = jnp.einsum("kcl,kc->kl", r, o_world[ids], precision="highest")
            a_g = jnp.einsum("bc,kcl->kbl", basis, r, precision="highest")
        groups.append({"type": typ, "ids": ids, "o": o_g, "a": a_g, "s": table.size[ids],
                       "vis": visible[ids], "first": total, "n": n})
        total += n
    return groups, total
