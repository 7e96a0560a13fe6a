"""Experimental: a whole frame (search and shading) as one Pallas kernel per room.

``envs.raycast_pallas`` finds each pixel's nearest candidate on chip; ``envs.render`` then
shades in XLA, gathering six per-geom arrays per pixel and materialising the hit point,
local point, normal and colour (400 bytes a pixel at 64x64 on an H100: the frame's
bottleneck once the search is a kernel, see the README). Here the same program goes on from
each pixel's key to its colour: the winning candidate's parameters are gathered from the
kernel's parameter block, and only the outputs leave the chip (depth, geom id, world normal,
colour before quantisation: 32 bytes a pixel).

Same semantics as ``envs.render.render`` (texture in the geom's local frame, Lambert key and
fill lights plus ambient, normals facing the camera, ``max_range`` misses), written
element-wise (struct of arrays) for the kernel; equal to it up to float rounding (tests).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
from jax import lax

from envs import raycast_pallas as rp
from envs import render as R
from envs.camera import camera_basis
from envs.raycast_core import NO_HIT, candidate_groups, key_mask
from envs.raytests import BOX, PLANE, SPHERE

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


def _normalised(v):
    inv = 1.0 / jnp.maximum(jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-12)
    return tuple(x * inv for x in v)


def surface(q, s, typ):
    """Local outward normal (3 arrays) and in-face mask (3 arrays) of local hit points q,
    sizes s, types typ: ``envs.render._surface`` element-wise."""
    one, zero = jnp.ones_like(q[0]), jnp.zeros_like(q[0])
    sphere = _normalised(q)
    caps = _normalised((q[0], q[1], q[2] - jnp.clip(q[2], -s[1], s[1])))
    r = tuple(jnp.abs(q[k]) / jnp.maximum(s[k], 1e-12) for k in range(3))
    f0 = (r[0] >= r[1]) & (r[0] >= r[2])  # argmax, first of ties
    f1 = ~f0 & (r[1] >= r[2])
    face = (f0, f1, ~f0 & ~f1)
    box = tuple(jnp.where(face[k], jnp.where(q[k] < 0, -one, one), zero) for k in range(3))
    plane = (zero, zero, one)
    is_plane, is_sphere, is_box = typ == PLANE, typ == SPHERE, typ == BOX
    normal = tuple(jnp.where(is_plane, plane[k], jnp.where(is_sphere, sphere[k], jnp.where(
        is_box, box[k], caps[k]))) for k in range(3))
    flat = is_plane | is_box
    in_face = tuple(jnp.where(flat, 1.0 - jnp.abs(jnp.where(is_plane, plane[k], box[k])), one)
                    for k in range(3))
    return normal, in_face


def _mod2(x):
    return x - 2.0 * jnp.floor(x * 0.5)


def texture(q, in_face, kind, freq, contrast, phase):
    """Texture factor of local points q: ``envs.render._texture`` element-wise."""
    checker = _mod2(sum(jnp.floor(q[k] * freq + phase) * in_face[k] for k in range(3)))
    stripes = _mod2(jnp.floor((q[0] * in_face[0] + q[1] * in_face[1] + q[2] * in_face[2])
                              * freq + phase))
    pattern = jnp.where(jnp.abs(kind - R.TEX_CHECKER) < 0.5, checker,
                        jnp.where(jnp.abs(kind - R.TEX_STRIPES) < 0.5, stripes, 0.0))
    return 1.0 - jnp.clip(contrast, 0.0, 1.0) * pattern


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
    n_local, in_face = surface(q, (row(12), row(13), row(14)), row(TYPE))
    n = tuple(rot[3 * a] * n_local[0] + rot[3 * a + 1] * n_local[1] + rot[3 * a + 2]
              * n_local[2] for a in range(3))
    away = n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0
    n = tuple(jnp.where(away, -x, x) for x in n)
    shade = R.AMBIENT + R.KEY * jnp.maximum(sum(n[k] * float(R._L_KEY[k]) for k in range(3)),
                                            0.0) \
        + R.FILL * jnp.maximum(sum(n[k] * float(R._L_FILL[k]) for k in range(3)), 0.0)
    factor = texture(q, in_face, *(row(TEX + k) for k in range(4))) * shade
    outs = {"depth": jnp.where(hit, t, jnp.float32(max_range)),
            "geom_id": jnp.where(hit, row(GID).astype(jnp.int32), -1)}
    for k, name in enumerate("xyz"):
        outs["n" + name] = jnp.where(hit, n[k], 0.0)
    for k, name in enumerate("rgb"):
        outs[name] = jnp.where(hit, row(RGB + k) * factor, R.BACKGROUND[k])
    for ref, name in zip(out_refs, OUTPUTS):
        ref[...] = outs[name]


def grid_render(geom_xpos, geom_xmat, table, pose, cfg, tile: int = 16, cull: bool = True,
                interpret: bool | None = None) -> dict:
    """``envs.render.render``'s outputs for one room's pinhole camera, from one kernel."""
    h, w = cfg.height, cfg.width
    pose = jnp.asarray(pose, jnp.float32)
    origin = pose[:3]
    basis = camera_basis(pose)
    groups, total = candidate_groups(geom_xpos, geom_xmat, table, origin, basis)
    if total == 0:  # nothing to hit: the scan path's empty frame
        return R.render(geom_xpos, geom_xmat, table, pose, cfg)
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
            "rgb": jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8),
            "geom_id": img["geom_id"],
            "normal": jnp.stack([img["nx"], img["ny"], img["nz"]], -1)}
