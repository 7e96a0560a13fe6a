"""Experimental: the pinhole-grid nearest-hit search as one Pallas kernel per room.

The same packed keys as ``envs.raycast_core.nearest`` (same candidates, same numbering), but
the loop over candidates runs inside the kernel with each pixel's key in registers, instead
of one XLA kernel per scan step reading and writing the key array. Grid: blocks of
``block`` pixels; each program loads the candidates' per-frame parameters (local origin,
direction coefficients, size, visibility: 16 floats each) one candidate at a time.

Status: checked against ``nearest`` in Pallas' interpret mode on the CPU (the tests); not
yet compiled or timed on a GPU. Not used by ``render`` unless asked (``chunk="pallas"``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from envs.raycast_core import NO_HIT, candidate_groups, key_mask, pack
from envs.raytests import HIT

PARAMS = 16  # o (3), A (3 x 3), s (3), visible (1)


def _kernel(p_ref, out_ref, *, groups, mask, width, height, fpx, block):
    i = pl.program_id(0)
    pix = i * block + jnp.arange(block, dtype=jnp.int32)
    xj = (pix % width).astype(jnp.float32) + (0.5 - width / 2)
    yi = -((pix // width).astype(jnp.float32) + (0.5 - height / 2))
    f = jnp.float32(fpx)
    norm2 = xj * xj + yi * yi + f * f
    key = jnp.full((block,), NO_HIT, jnp.int32)
    for typ, first, n in groups:
        def body(k, key, typ=typ, first=first):
            c = first + k
            p = [p_ref[j, c] for j in range(PARAMS)]
            o, s = (p[0], p[1], p[2]), (p[12], p[13], p[14])
            d = tuple((xj * p[3 + a] + f * p[9 + a]) + yi * p[6 + a] for a in range(3))
            return jnp.minimum(key, pack(HIT[typ](o, d, s, norm2), p[15] > 0.5, c, mask))

        key = lax.fori_loop(0, n, body, key)
    out_ref[...] = key


def grid_keys(geom_xpos, geom_xmat, table, origin, basis, height, width, fpx,
              block: int = 256, interpret: bool | None = None):
    """Packed keys (H, W) and (ids (N,), mask) of one room's pinhole grid (one kernel)."""
    groups, total = candidate_groups(geom_xpos, geom_xmat, table, origin, basis)
    if total == 0:
        return jnp.full((height, width), NO_HIT, jnp.int32), jnp.zeros(1, jnp.int32), 0
    mask = key_mask(total)
    # (16, N): o, A (rows b, columns axis), s, visible
    params = jnp.concatenate([
        jnp.concatenate([g["o"], g["a"].reshape(-1, 9), g["s"],
                         g["vis"].astype(jnp.float32)[:, None]], axis=1) for g in groups], 0).T
    static_groups = tuple((g["type"], g["first"], g["n"]) for g in groups)
    p = height * width
    blk = min(block, int(pl.next_power_of_2(p)))
    n_blocks = -(-p // blk)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    kern = functools.partial(_kernel, groups=static_groups, mask=mask, width=width,
                             height=height, fpx=float(fpx), block=blk)
    keys = pl.pallas_call(
        kern,
        out_shape=jax.ShapeDtypeStruct((n_blocks * blk,), jnp.int32),
        grid=(n_blocks,),
        in_specs=[pl.BlockSpec(params.shape, lambda i: (0, 0))],
        out_specs=pl.BlockSpec((blk,), lambda i: (i,)),
        interpret=interpret,
    )(params)
    ids = jnp.concatenate([g["ids"] for g in groups])
    return keys[:p].reshape(height, width), ids, mask
