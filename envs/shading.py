"""Shading of the fast ray caster's hits, for both of its frame programs.

The scan path (``envs.render``) shades in XLA after the search, on arrays of hit points
(P, 3); the whole-frame Pallas kernel (``envs.render_pallas``) shades inside the kernel,
element-wise (struct of arrays: a point is a tuple of three arrays). Both forms are here,
side by side, with the lights and constants they share; each ``*_elementwise`` function
computes what its array-form namesake computes, up to float rounding (the tests).

Colour is ``rgba[:3] * texture * shade``:
- texture: a procedural pattern (plain, checker, stripes) evaluated at the hit point in the
  geom's local frame, so the pattern moves with the object; the parameters per geom are
  ``[kind, cycles per metre, contrast 0..1, phase]``; on flat faces (planes, box faces) the
  face's normal axis is dropped from the pattern;
- shade: Lambert shading from a key and a fill directional light plus ambient, with the
  normal turned to face the camera (two-sided);
- a miss is ``BACKGROUND``; colours are clipped to [0, 1] and rounded to uint8.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs.objects import TEX_CHECKER, TEX_PLAIN, TEX_STRIPES  # noqa: F401  (defined there)
from envs.raytests import BOX, PLANE, SPHERE

L_KEY = np.array([0.25, 0.5, 0.83], np.float32) / np.linalg.norm([0.25, 0.5, 0.83])
L_FILL = np.array([-0.5, -0.3, 0.3], np.float32) / np.linalg.norm([-0.5, -0.3, 0.3])
AMBIENT, KEY, FILL = 0.3, 0.6, 0.25
BACKGROUND = (0.0, 0.0, 0.0)


# --- array form: points (P, 3) -------------------------------------------------------------

def surface(q, s, typ):
    """Local outward normal (P, 3) and in-face mask (P, 3) of local hit points q (P, 3) on
    geoms of sizes s (P, 3) and MuJoCo types typ (P,)."""
    eye = jnp.eye(3, dtype=jnp.float32)
    n_plane = jnp.broadcast_to(eye[2], q.shape)
    n_sphere = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    axis = q.at[:, 2].add(-jnp.clip(q[:, 2], -s[:, 1], s[:, 1]))
    n_caps = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    face = jnp.argmax(jnp.abs(q) / jnp.maximum(s, 1e-12), axis=-1)
    n_box = eye[face] * jnp.where(jnp.take_along_axis(q, face[:, None], 1) < 0, -1.0, 1.0)
    t = typ[:, None]
    normal = jnp.where(
        t == PLANE, n_plane, jnp.where(t == SPHERE, n_sphere, jnp.where(t == BOX, n_box, n_caps))
    )
    flat = (t == PLANE) | (t == BOX)  # flat faces: drop the normal axis from the pattern
    in_face = jnp.where(flat, 1.0 - jnp.abs(jnp.where(t == PLANE, n_plane, n_box)), 1.0)
    return normal, in_face


def texture(q, in_face, tex):
    """Texture factor (P,) at local points q (P, 3) for parameters tex (P, 4)."""
    kind, freq, contrast, phase = (tex[:, i] for i in range(4))
    u = q * freq[:, None] + phase[:, None]
    checker = jnp.mod(jnp.sum(jnp.floor(u) * in_face, -1), 2.0)
    stripes = jnp.mod(jnp.floor(jnp.sum(q * in_face, -1) * freq + phase), 2.0)
    kind = jnp.round(kind)
    pattern = jnp.where(kind == TEX_CHECKER, checker, jnp.where(kind == TEX_STRIPES, stripes, 0))
    return 1.0 - jnp.clip(contrast, 0.0, 1.0) * pattern


def face_camera(normal, dirs):
    """World normals (P, 3) turned to face rays of directions dirs (P, 3)."""
    return jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)


def lambert(normal):
    """Shade (P,) of world normals (P, 3): ambient plus the key and fill lights."""
    return (
        AMBIENT
        + KEY * jnp.maximum(jnp.matmul(normal, jnp.asarray(L_KEY), precision="highest"), 0.0)
        + FILL * jnp.maximum(jnp.matmul(normal, jnp.asarray(L_FILL), precision="highest"), 0.0)
    )


# --- element-wise form: a point is a tuple of three arrays ---------------------------------

def _normalised(v):
    inv = 1.0 / jnp.maximum(jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-12)
    return tuple(x * inv for x in v)


def surface_elementwise(q, s, typ):
    """``surface`` element-wise: local outward normal (3 arrays) and in-face mask (3 arrays)
    of local hit points q, sizes s (3 arrays each) and types typ."""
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


def texture_elementwise(q, in_face, kind, freq, contrast, phase):
    """``texture`` element-wise: the texture factor of local points q (3 arrays)."""
    checker = _mod2(sum(jnp.floor(q[k] * freq + phase) * in_face[k] for k in range(3)))
    stripes = _mod2(jnp.floor((q[0] * in_face[0] + q[1] * in_face[1] + q[2] * in_face[2])
                              * freq + phase))
    pattern = jnp.where(jnp.abs(kind - TEX_CHECKER) < 0.5, checker,
                        jnp.where(jnp.abs(kind - TEX_STRIPES) < 0.5, stripes, 0.0))
    return 1.0 - jnp.clip(contrast, 0.0, 1.0) * pattern


def face_camera_elementwise(n, d):
    """``face_camera`` element-wise: normals n turned to face rays d (3 arrays each)."""
    away = n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0
    return tuple(jnp.where(away, -x, x) for x in n)


def lambert_elementwise(n):
    """``lambert`` element-wise: the shade of world normals n (3 arrays)."""
    return AMBIENT + KEY * jnp.maximum(sum(n[k] * float(L_KEY[k]) for k in range(3)), 0.0) \
        + FILL * jnp.maximum(sum(n[k] * float(L_FILL[k]) for k in range(3)), 0.0)


# --- the frame ----------------------------------------------------------------------------

def to_rgb(colour):
    """uint8 colours of float colours (clipped to [0, 1], rounded)."""
    return jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def empty_frame(cfg) -> dict:
    """The frame of a room with nothing to hit (every pixel a miss), as the renderers return
    it: depth ``max_range``, rgb ``BACKGROUND``, geom id -1, normal zero."""
    h, w = cfg.height, cfg.width
    return {"depth": jnp.full((h, w), jnp.float32(cfg.max_range), jnp.float32),
            "rgb": jnp.broadcast_to(to_rgb(jnp.asarray(BACKGROUND, jnp.float32)), (h, w, 3)),
            "geom_id": jnp.full((h, w), -1, jnp.int32),
            "normal": jnp.zeros((h, w, 3), jnp.float32)}
