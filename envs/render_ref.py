"""Reference depth renderer: ``mjx.ray`` vmapped over every pixel (and over rooms).

Slow (it materialises every pixel against every geom) but built only on MJX's own ray
code; the fast path in ``envs.render`` is tested against it and against C ``mj_ray``.

Visibility, as in MuJoCo's C ``mj_ray`` and in ``mjx.ray``: a geom with no material is
skipped when its ``geom_rgba`` alpha is 0; a geom with a material is skipped when the
material's alpha is 0 (its own rgba alpha is then ignored). Inactive (parked) geoms are
made invisible here by detaching their material (``geom_matid = -1``) and zeroing their
rgba alpha, both as traced model fields. ``geomgroup`` is left empty (all groups), and
static geoms are included (``flg_static``), as in the fast path.

``mjx.ray`` indexes ``mat_rgba`` unconditionally, so the MJCF must declare at least one
``<material>`` (it need not be assigned to any geom).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from envs.quiet_mjx import mjx

from envs.camera import CameraConfig, ray_directions_world


def _with_fields(m: mjx.Model, geom_size=None, geom_rgba=None, active=None) -> mjx.Model:
    """Model with traced per-room overrides; inactive geoms made invisible to ``mjx.ray``."""
    fields = {}
    if geom_size is not None:
        fields["geom_size"] = jnp.asarray(geom_size, jnp.float32)
    rgba = jnp.asarray(m.geom_rgba if geom_rgba is None else geom_rgba, jnp.float32)
    if active is not None:
        active = jnp.asarray(active, bool)
        rgba = rgba.at[:, 3].set(jnp.where(active, rgba[:, 3], 0.0))
        fields["geom_matid"] = jnp.where(active, jnp.asarray(m.geom_matid), -1)
    if geom_rgba is not None or active is not None:
        fields["geom_rgba"] = rgba
    return m.replace(**fields) if fields else m


def render_ref(
    m: mjx.Model,
    d: mjx.Data,
    pose,
    cfg: CameraConfig,
    geom_size=None,
    geom_rgba=None,
    active=None,
) -> dict:
    """Depth and geom id of one room by ``mjx.ray`` per pixel.

    Args:
      m: MJX model (``mjx.put_model``); close over it, do not pass it through vmap.
      d: MJX data of this room with ``geom_xpos`` / ``geom_xmat`` computed.
      pose: (5,) camera pose.
      cfg: static camera configuration.
      geom_size: optional (G, 3) per-room sizes.
      geom_rgba: optional (G, 4) per-room colours.
      active: optional (G,) bool; inactive geoms are invisible.

    Returns:
      dict with depth (H, W) float32 (``max_range`` on a miss or beyond it) and
      geom_id (H, W) int32 (-1 on a miss).
    """
    mm = _with_fields(m, geom_size, geom_rgba, active)
    dirs, origin = ray_directions_world(pose, cfg)
    flat = dirs.reshape(-1, 3)
    dist, gid = jax.vmap(lambda v: mjx.ray(mm, d, origin, v))(flat)
    hit = (gid >= 0) & (dist >= 0) & (dist <= cfg.max_range)
    h, w = cfg.height, cfg.width
    return {
        "depth": jnp.where(hit, dist, cfg.max_range).astype(jnp.float32).reshape(h, w),
        "geom_id": jnp.where(hit, gid, -1).astype(jnp.int32).reshape(h, w),
    }


def render_ref_batch(
    m: mjx.Model,
    d: mjx.Data,
    pose,
    cfg: CameraConfig,
    geom_size=None,
    geom_rgba=None,
    active=None,
) -> dict:
    """``render_ref`` over B rooms sharing one model template.

    Args:
      m: MJX model (unbatched; per-room fields go through the optional arguments).
      d: batched MJX data (every leaf has a leading B axis, e.g. from ``vmap(mjx.kinematics)``).
      pose: (B, 5) camera poses.
      cfg: static camera configuration.
      geom_size, geom_rgba, active: optional per-room fields with a leading B axis.

    Returns:
      dict with depth (B, H, W) float32 and geom_id (B, H, W) int32.
    """
    extra = {"geom_size": geom_size, "geom_rgba": geom_rgba, "active": active}
    names = [k for k, v in extra.items() if v is not None]

    def one(d1, p1, *vals):
        return render_ref(m, d1, p1, cfg, **dict(zip(names, vals)))

    return jax.vmap(one)(d, pose, *[extra[k] for k in names])
