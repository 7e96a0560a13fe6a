"""Experimental: a whole frame (search and shading) as one Pallas kernel per room.

``envs.raycast_pallas`` finds each pixel's nearest candidate on chip; ``envs.render`` then
shades in XLA, gathering six per-geom arrays per pixel and materialising the hit point,
local point, normal and colour (400 bytes a pixel at 64x64 on an H100: the frame's
bottleneck once the search is a kernel, see the README). Here the same program goes on from
each pixel's key to its colour: the winning candidate's parameters are gathered from the
kernel's parameter block, and only the outputs leave the chip (depth, geom id, world normal,
colour before quantisation: 32 bytes a pixel).

Same semantics as ``envs.render.render`` (texture in the geom's local frame, Lambert key and
fill lights plus ambient, normals facing the camera, ``max_range`` misses): the element-wise
(struct of arrays) form of ``envs.shading``; equal to it up to float rounding (tests).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
from jax import lax

from envs import raycast_pallas as rp
from envs import shading as S
from envs.camera import camera_basis
from envs.raycast_core import NO_HIT, candidate_groups, key_mask

# rows of the parameter block after raycast_pallas.PARAMS: origin - position (3, world),
# rotation (9, row-major), colour (3), texture (4), type (1), geom id (1)
REL, ROT, RGB, TEX, TYPE, GID = (rp.PARAMS + k for k in (0, 3, 12, 15, 19, 20))
OUTPUTS = ("depth", "geom_id", "nx", "ny", "nz", "r", "g", "b")


def _extra(g):
    """(n, 21) shading rows of one candidate group (see REL..GID)."""
    n = g["n"]
    return jnp.concatenate([
        g["rel"], g["rot"].reshape(n, 9), g["rgb"], g["tex"],
        jnp.full((n, 1), g["type"], jnp.float32), g["ids"].astype(jnp.float32)[:, None]], 1)


def _kernel(p_ref, cam_ref, *out_refs, groups, mask, width, height, fpx, tile, cull,
            max_range):
    xj, yi, f, norm2, cone = rp.tile_rays(width, height, fpx, tile)
    key = rp.search(p_ref, xj, yi, f, norm2, cone, groups, mask, cull)
    found = key != NO_HIT
    c = jnp.where(found, key & mask, 0)
    t = lax.bitcast_convert_type((key & ~mask) | ((mask + 1) >> 1), jnp.float32)
    norm = jnp.sqrt(norm2)
    t = jnp.where(found, t * norm, jnp.inf)
    hit = t <= max_range
    cam = [cam_ref[k] for k in range(9)]  # right, up, forward (world)
    d = tuple((xj * cam[a] + yi * cam[3 + a] + f * cam[6 + a]) / norm for a in range(3))
    row = lambda j: p_ref[j, c]
    th = jnp.where(hit, t, 0.0)
    point = tuple(row(REL + k) + th * d[k] for k in range(3))  # hit point - geom position
    rot = [row(ROT + k) for k in range(9)]
    q = tuple(rot[l] * point[0] + rot[3 + l] * point[1] + rot[6 + l] * point[2]
              for l in range(3))  # R^T (point - position)
    n_local, in_face = S.surface_elementwise(q, (row(12), row(13), row(14)), row(TYPE))
    n = tuple(rot[3 * a] * n_local[0] + rot[3 * a + 1] * n_local[1] + rot[3 * a + 2]
              * n_local[2] for a in range(3))
    n = S.face_camera_elementwise(n, d)
    shade = S.lambert_elementwise(n)
    factor = S.texture_elementwise(q, in_face, *(row(TEX + k) for k in range(4))) * shade
    outs = {"depth": jnp.where(hit, t, jnp.float32(max_range)),
            "geom_id": jnp.where(hit, row(GID).astype(jnp.int32), -1)}
    for k, name in enumerate("xyz"):
        outs["n" + name] = jnp.where(hit, n[k], 0.0)
    for k, name in enumerate("rgb"):
        outs[name] = jnp.where(hit, row(RGB + k) * factor, S.BACKGROUND[k])
    for ref, name in zip(out_refs, OUTPUTS):
        ref[...] = outs[name]


def grid_render(geom_xpos, geom_xmat, table, pose, cfg, tile: int = 16, cull: bool = True,
                interpret: bool | None = None) -> dict:
    """``envs.render.render``'s outputs for one room's pinhole camera, from one kernel
    (``tile``, ``cull``: see ``envs.raycast_pallas.TileSpec``)."""
    h, w = cfg.height, cfg.width
    pose = jnp.asarray(pose, jnp.float32)
    origin = pose[:3]
    basis = camera_basis(pose)
    groups, total = candidate_groups(geom_xpos, geom_xmat, table, origin, basis)
    if total == 0:  # nothing to hit
        return S.empty_frame(cfg)
    pos = jnp.asarray(geom_xpos, jnp.float32)
    rot = jnp.asarray(geom_xmat, jnp.float32).reshape(-1, 3, 3)
    for g in groups:
        g.update(rel=origin - pos[g["ids"]], rot=rot[g["ids"]], rgb=table.rgba[g["ids"], :3],
                 tex=table.texture[g["ids"]])
    params = rp.candidate_params(groups, geom_xpos, origin, basis, extra=_extra)
    cam = jnp.pad(basis.reshape(9), (0, 7))
    kern = functools.partial(
        _kernel, groups=tuple((g["type"], g["first"], g["n"]) for g in groups),
        mask=key_mask(total), width=w, height=h, fpx=float(cfg.focal_px), tile=tile,
        cull=cull, max_range=float(cfg.max_range))
    dtypes = [jnp.int32 if name == "geom_id" else jnp.float32 for name in OUTPUTS]
    img = dict(zip(OUTPUTS, rp.tiled_call(kern, [params, cam], dtypes, h, w, tile, interpret)))
    colour = jnp.stack([img["r"], img["g"], img["b"]], -1)
    return {"depth": img["depth"],
            "rgb": S.to_rgb(colour),
            "geom_id": img["geom_id"],
            "normal": jnp.stack([img["nx"], img["ny"], img["nz"]], -1)}
