"""Ray/geom intersection tests of the fast ray caster, in MuJoCo ``mj_ray``'s semantics.

Struct-of-arrays form: o = (ox, oy, oz) local origins and s = (sx, sy, sz) sizes, each
broadcastable against d = (dx, dy, dz), the local ray directions (not necessarily unit), and
a = |d|^2. Each test returns t in units of |d|, inf where the ray misses. Only element-wise
operations, so a caller may broadcast geoms against pixels and let XLA fuse the test into a
reduction over geoms.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco

_G = mujoco.mjtGeom
PLANE, SPHERE, CAPSULE, BOX = (int(t) for t in (_G.mjGEOM_PLANE, _G.mjGEOM_SPHERE,
                                                 _G.mjGEOM_CAPSULE, _G.mjGEOM_BOX))
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, BOX)
MINVAL = 1e-15  # mujoco.mjMINVAL


def _quad(b: jax.Array, c: jax.Array, a=1.0) -> tuple[jax.Array, jax.Array]:
    """Non-negative roots of ``a x^2 + 2 b x + c = 0`` (inf where none), as MuJoCo."""
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    a = jnp.where(a == 0, MINVAL, a)
    x0, x1 = (-b - sq) / a, (-b + sq) / a
    bad = det < MINVAL
    return jnp.where(bad | (x0 < 0), jnp.inf, x0), jnp.where(bad | (x1 < 0), jnp.inf, x1)


def _safe(x: jax.Array) -> jax.Array:
    return jnp.where(x == 0, MINVAL, x)


def _hit_plane(o, d, s, _a):
    t = -o[2] / _safe(d[2])
    ok = (d[2] <= -MINVAL) & (t >= 0)
    for k in (0, 1):  # finite rectangle when size > 0
        ok &= (s[k] <= 0) | (jnp.abs(o[k] + t * d[k]) <= s[k])
    return jnp.where(ok, t, jnp.inf)


def _hit_sphere(o, d, s, a):
    b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
    x0, x1 = _quad(b, o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - s[0] * s[0], a)
    return jnp.where(jnp.isinf(x0), x1, x0)


def _hit_capsule(o, d, s, a):
    r, h = s[0], s[1]
    bxy = o[0] * d[0] + o[1] * d[1]
    cxy = o[0] * o[0] + o[1] * o[1] - r * r
    x0, x1 = _quad(bxy, cxy, d[0] * d[0] + d[1] * d[1])
    x = jnp.where(jnp.isinf(x0), x1, x0)
    x = jnp.where(jnp.abs(o[2] + x * d[2]) <= h, x, jnp.inf)
    for sign in (1.0, -1.0):  # top cap, bottom cap: accept only the outer half-sphere
        dz = o[2] - sign * h
        y0, y1 = _quad(bxy + dz * d[2], cxy + dz * dz, a)
        for y in (y0, y1):
            x = jnp.where((sign * (o[2] + y * d[2]) >= h) & (y < x), y, x)
    return x


def _hit_box(o, d, s, _a):
    tn, tf = None, None
    for k in range(3):
        inv = 1.0 / _safe(d[k])
        t1, t2 = (-s[k] - o[k]) * inv, (s[k] - o[k]) * inv
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        tn = lo if tn is None else jnp.maximum(tn, lo)
        tf = hi if tf is None else jnp.minimum(tf, hi)
    t = jnp.where(tn >= 0, tn, tf)
    return jnp.where((tn <= tf) & (tf >= 0), t, jnp.inf)


HIT = {PLANE: _hit_plane, SPHERE: _hit_sphere, CAPSULE: _hit_capsule, BOX: _hit_box}
