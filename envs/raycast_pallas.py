"""Experimental: the pinhole-grid nearest-hit search as one Pallas kernel per room.

The same packed keys as ``envs.raycast_core.nearest`` (same candidates, same numbering), but
the loop over candidates runs inside the kernel with each pixel's key in registers, instead
of one XLA kernel per scan step reading and writing the key array. Grid: square tiles of
``tile x tile`` pixels; each program loads the candidates' per-frame parameters (local
origin, direction coefficients, size, visibility, bounding sphere: 20 floats each) one
candidate at a time.

Tile culling (``cull``): a candidate is tested on a tile only if its bounding sphere meets
the tile's cone of rays (axis through the tile's centre, half-angle to its farthest corner),
a uniform branch per program, so a tile skips the geoms it cannot see. Conservative: a
sphere that meets no ray of the tile cannot be hit by one, so the keys are the same.

Status: checked against ``nearest`` in Pallas' interpret mode on the CPU (the tests). Used
by ``envs.render.render`` only when asked (``kernel="pallas"``, its tiling a ``TileSpec``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl

from envs.raycast_core import NO_HIT, candidate_groups, key_mask, pack
from envs.raytests import BOX, CAPSULE, HIT, PLANE, SPHERE

PARAMS = 20  # o (3), A (3 x 3), s (3), visible (1), centre in camera frame (3), radius (1)


@dataclasses.dataclass(frozen=True)
class TileSpec:
    """Static tiling of the Pallas frame kernels (this search and ``envs.render_pallas``).

    Attributes:
      tile: side of a program's square tile of pixels, a power of two.
      cull: whether a tile tests only the candidates whose bounding sphere meets its cone.
    """

    tile: int = 16
    cull: bool = True


def bounding_radius(typ: int, s: jax.Array) -> jax.Array:
    """Radius (n,) of a sphere about the geom's centre holding geoms of type `typ`, sizes
    s (n, 3); inf for planes (an infinite plane, or one whose extent we do not bound)."""
    if typ == SPHERE:
        return s[:, 0]
    if typ == CAPSULE:
        return s[:, 0] + s[:, 1]
    if typ == BOX:
        return jnp.linalg.norm(s, axis=-1)
    assert typ == PLANE
    return jnp.full(s.shape[:1], jnp.inf, jnp.float32)


def _tile_cone(i, tiles_x, tile, width, height, f):
    """(axis (3 scalars, unit), cos, sin of the half-angle) of program i's tile of rays."""
    ti, tj = i // tiles_x, i % tiles_x
    x0 = (tj * tile).astype(jnp.float32) - width / 2
    y0 = height / 2 - (ti * tile).astype(jnp.float32)
    x1, y1 = x0 + tile, y0 - tile
    ax, ay = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    inv = lax.rsqrt(ax * ax + ay * ay + f * f)
    ax, ay, af = ax * inv, ay * inv, f * inv
    cos_t = None
    for x in (x0, x1):
        for y in (y0, y1):
            c = (x * ax + y * ay + f * af) * lax.rsqrt(x * x + y * y + f * f)
            cos_t = c if cos_t is None else jnp.minimum(cos_t, c)
    cos_t = jnp.clip(cos_t, -1.0, 1.0)
    return (ax, ay, af), cos_t, jnp.sqrt(1.0 - cos_t * cos_t)


def _sees(v, r, axis, cos_t, sin_t):
    """Whether a sphere (centre v in the camera frame, radius r) meets the cone: the angle
    from the axis to v is at most the half-angle plus the sphere's angular radius."""
    r = r * (1.0 + 1e-4) + 1e-5  # float slack: never cull a sphere that touches the cone
    d2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    inside = r * r >= d2
    inv = lax.rsqrt(jnp.maximum(d2, 1e-30))
    cos_a = (v[0] * axis[0] + v[1] * axis[1] + v[2] * axis[2]) * inv
    sin_p = jnp.minimum(r * inv, 1.0)
    cos_p = jnp.sqrt(1.0 - sin_p * sin_p)
    return inside | (cos_a >= cos_t * cos_p - sin_t * sin_p)


def tile_rays(width, height, fpx, tile):
    """In a kernel: (xj, yi, f, norm2, cone) of this program's tile: the pixel terms of its
    tile * tile rays (tile-major order) and the tile's cone (``_tile_cone``)."""
    i = pl.program_id(0)
    tiles_x = -(-width // tile)
    p = jnp.arange(tile * tile, dtype=jnp.int32)
    row, col = (i // tiles_x) * tile + p // tile, (i % tiles_x) * tile + p % tile
    xj = col.astype(jnp.float32) + (0.5 - width / 2)
    yi = -(row.astype(jnp.float32) + (0.5 - height / 2))
    f = jnp.float32(fpx)
    norm2 = xj * xj + yi * yi + f * f
    return xj, yi, f, norm2, _tile_cone(i, tiles_x, tile, width, height, f)


def _kernel(p_ref, out_ref, *, groups, mask, width, height, fpx, tile, cull):
    xj, yi, f, norm2, cone = tile_rays(width, height, fpx, tile)
    out_ref[...] = search(p_ref, xj, yi, f, norm2, cone, groups, mask, cull)


def search(p_ref, xj, yi, f, norm2, cone, groups, mask, cull):
    """In a kernel: the packed keys of the tile's rays over all candidates of `p_ref`."""
    key = jnp.full(xj.shape, NO_HIT, jnp.int32)
    for typ, first, n in groups:
        def test(c, key, typ=typ):
            q = [p_ref[j, c] for j in range(16)]
            o, s = (q[0], q[1], q[2]), (q[12], q[13], q[14])
            d = tuple((xj * q[3 + a] + f * q[9 + a]) + yi * q[6 + a] for a in range(3))
            return jnp.minimum(key, pack(HIT[typ](o, d, s, norm2), q[15] > 0.5, c, mask))

        def body(k, key, test=test, first=first):
            c = first + k
            if not cull:
                return test(c, key)
            v = (p_ref[16, c], p_ref[17, c], p_ref[18, c])
            seen = _sees(v, p_ref[19, c], *cone) & (p_ref[15, c] > 0.5)
            return lax.cond(seen, test, lambda c, key: key, c, key)

        key = lax.fori_loop(0, n, body, key)
    return key


def candidate_params(groups, geom_xpos, origin, basis, extra=None):
    """(R, N') float32 kernel input: per candidate (columns, in candidate order) o, A (rows b,
    columns axis), s, visible, centre in the camera frame, bounding radius (``PARAMS`` rows),
    then the rows of ``extra(group)`` ((n, k) per group) if given; both axes padded to a
    power of two (Triton block shapes)."""
    pos = jnp.asarray(geom_xpos, jnp.float32)
    rel = lambda g: jnp.matmul(pos[g["ids"]] - jnp.asarray(origin, jnp.float32), jnp.asarray(
        basis, jnp.float32).T, precision="highest")  # centres in the camera frame (right, up, fwd)
    params = jnp.concatenate([
        jnp.concatenate([g["o"], g["a"].reshape(-1, 9), g["s"],
                         g["vis"].astype(jnp.float32)[:, None], rel(g),
                         bounding_radius(g["type"], g["s"])[:, None]]
                        + ([] if extra is None else [extra(g)]), axis=1)
        for g in groups], 0).T
    rows, total = params.shape
    return jnp.pad(params, ((0, int(pl.next_power_of_2(rows)) - rows),
                            (0, int(pl.next_power_of_2(total)) - total)))


def tiled_call(kern, inputs, dtypes, height, width, tile, interpret=None):
    """Runs `kern(*input_refs, *output_refs)` once per ``tile x tile`` tile of a (height,
    width) frame (``tile_rays`` gives a program its rays): each input is passed whole (its
    shape a power of two per axis), each output is one value per pixel of a dtype in
    `dtypes`; returns the outputs as (height, width) images. Interpret mode off the GPU."""
    if tile <= 0 or tile & (tile - 1):
        raise ValueError(f"tile must be a power of two, got {tile}")
    tiles_y, tiles_x = -(-height // tile), -(-width // tile)
    pix = tile * tile
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    outs = pl.pallas_call(
        kern,
        out_shape=[jax.ShapeDtypeStruct((tiles_y * tiles_x * pix,), d) for d in dtypes],
        grid=(tiles_y * tiles_x,),
        in_specs=[pl.BlockSpec(x.shape, lambda i, nd=x.ndim: (0,) * nd) for x in inputs],
        out_specs=[pl.BlockSpec((pix,), lambda i: (i,)) for _ in dtypes],
        interpret=interpret,
    )(*inputs)
    return [o.reshape(tiles_y, tiles_x, tile, tile).transpose(0, 2, 1, 3).reshape(
        tiles_y * tile, tiles_x * tile)[:height, :width] for o in outs]


def grid_keys(geom_xpos, geom_xmat, table, origin, basis, height, width, fpx,
              tile: int = 16, cull: bool = True, interpret: bool | None = None):
    """Packed keys (H, W) and (ids (N,), mask) of one room's pinhole grid (one kernel)."""
    groups, total = candidate_groups(geom_xpos, geom_xmat, table, origin, basis)
    if total == 0:
        return jnp.full((height, width), NO_HIT, jnp.int32), jnp.zeros(1, jnp.int32), 0
    mask = key_mask(total)
    params = candidate_params(groups, geom_xpos, origin, basis)
    kern = functools.partial(_kernel, groups=tuple((g["type"], g["first"], g["n"])
                                                   for g in groups),
                             mask=mask, width=width, height=height, fpx=float(fpx), tile=tile,
                             cull=cull)
    (keys,) = tiled_call(kern, [params], [jnp.int32], height, width, tile, interpret)
    return keys, jnp.concatenate([g["ids"] for g in groups]), mask


def tile_visits(geom_xpos, geom_xmat, table, origin, basis, height, width, fpx,
                tile: int = 16) -> np.ndarray:
    """(tiles, N) bool: which candidates the culled kernel tests on which tile (NumPy, for
    tests and the benchmark's culling rate)."""
    groups, total = candidate_groups(geom_xpos, geom_xmat, table, origin, basis)
    params = candidate_params(groups, geom_xpos, origin, basis)[:, :total]  # the kernel's
    v, r, vis = (params[16], params[17], params[18]), params[19], params[15] > 0.5
    tiles_x = -(-width // tile)
    n_tiles = -(-height // tile) * tiles_x
    out = np.zeros((n_tiles, total), bool)
    for i in range(n_tiles):
        cone = _tile_cone(jnp.int32(i), tiles_x, tile, width, height, jnp.float32(fpx))
        out[i] = np.asarray(_sees(v, r, *cone) & vis)
    return out
