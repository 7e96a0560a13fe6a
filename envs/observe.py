"""Rendering a family's rooms: template kinematics (MJX) followed by the fused ray caster."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs import mjx_model
from envs import navigation as nav
from envs import template as tp
from envs.camera import CameraConfig
from envs.raytests import SUPPORTED_TYPES
from envs.render import KERNELS, GeomTable, geom_table_from_model, render  # noqa: F401
# (KERNELS: re-exported, the values of envs.env.EnvConfig.render_kernel)

RENDER_FIELDS = ("geom_size", "geom_rgba", "geom_texture")


def agent_pose(agent_start) -> np.ndarray:
    """(i, j, heading) lattice start -> pose (x, y, z, yaw, pitch), float32."""
    i, j, h = (int(v) for v in np.asarray(agent_start))
    return np.array([nav.LATTICE * i, nav.LATTICE * j, nav.CAMERA_HEIGHT, h * np.pi / 2, 0.0],
                    np.float32)


def shown_geoms(family: str, geom_rgba, xp=jnp):
    """(..., G) bool: the geoms a room shows (alpha > 0, not an object's collision geom);
    `xp` is `jnp` (traced) or `np` (host side)."""
    _, lay = tp.template_model(family)
    is_col = np.zeros(np.shape(geom_rgba)[-2], bool)
    is_col[lay.obj_collision] = True
    return (geom_rgba[..., 3] > 0) & ~xp.asarray(is_col)


def render_capacity(family: str, geom_rgba: np.ndarray, multiple: int = 8
                    ) -> tuple[int, ...]:
    """Static per-type candidate counts covering every room of `geom_rgba` (R, G, 4).

    Per entry of `SUPPORTED_TYPES`, the most geoms of that type any of the rooms shows,
    rounded up to `multiple` (so datasets of similar rooms share one compiled program) and
    capped at the template's count. Host-side, from the dataset, before anything is traced.
    """
    m, _ = tp.template_model(family)
    shown = shown_geoms(family, np.asarray(geom_rgba), np).reshape(-1, m.ngeom)
    caps = []
    for typ in SUPPORTED_TYPES:
        of_type = np.asarray(m.geom_type) == typ
        most = int(shown[:, of_type].sum(1).max()) if of_type.any() else 0
        caps.append(min(int(of_type.sum()), -(-most // multiple) * multiple))
    return tuple(caps)


def room_table(family: str, fields: dict, capacity: tuple[int, ...] | None = None
               ) -> GeomTable:
    """The renderer's geom table for one room (or a batch, with a leading axis).

    `capacity` (static; see `render_capacity`) limits the geoms tested per type to the ones a
    room shows."""
    m, _ = tp.template_model(family)
    rgba = jnp.asarray(fields["geom_rgba"], jnp.float32)
    table = geom_table_from_model(m, texture=fields["geom_texture"],
                                  active=shown_geoms(family, rgba),
                                  size=fields["geom_size"], rgba=rgba)
    return dataclasses.replace(table, capacity=capacity)


def render_room(family: str, cfg: CameraConfig, mx, fields: dict, qpos: jax.Array,
                pose: jax.Array) -> dict:
    """One room's RGB-D frame at `pose`: {depth, rgb, geom_id, normal}.

    `mx` is `mjx_model.template(family)`, fetched outside any trace (it is cached).
    """
    xpos, xmat, _ = mjx_model.kinematics(mx, fields, qpos)
    return render(xpos, xmat, room_table(family, fields), pose, cfg)


@functools.lru_cache(maxsize=None)
def batched_render(family: str, cfg: CameraConfig):
    """jit(vmap(render_room)) over rooms for a family and camera."""
    mx = mjx_model.template(family)
    return jax.jit(jax.vmap(functools.partial(render_room, family, cfg, mx)))


def device_fields(fields: dict) -> dict:
    """Model and render fields of one room or a batch as float32 device arrays."""
    out = mjx_model.device_fields(fields)
    out["geom_texture"] = jnp.asarray(np.asarray(fields["geom_texture"]), jnp.float32)
    return out
