"""Fused RGB-D ray caster for MJX scenes of planes, boxes, spheres and capsules.

One room per call; ``render_batch`` vmaps over rooms. Per frame, every geom's world pose is
turned into a local ray origin once; the nearest-hit search (``envs.raycast_core``) then
scans over chunks of candidate geoms, carrying one packed (distance, candidate) int32 key per
pixel, so ``(pixels, geoms)`` is never materialised. Camera rays are separable (column
term + row term + focal term), so a geom-frame ray direction costs three multiply-adds per
component and pixel. Shading is deferred: only the winning geom of each pixel is gathered.
``chunk`` (candidates per scan step) and the table's ``capacity`` are static.

The frame's kernel (``kernel``, static, one of ``KERNELS``): "scan" (the default: the
``lax.scan`` search above, shading in XLA), "pallas" (the search as one Pallas kernel,
``envs.raycast_pallas``; shading in XLA) or "pallas-shade" (search and shading in one Pallas
kernel, ``envs.render_pallas``); the Pallas kernels' tiling is a ``TileSpec`` (``tiles``),
and they run in interpret mode off the GPU. Same frames from each (tests).

Ray semantics follow MuJoCo's ``mj_ray`` (checked against the C function in the tests):
- a ray starting inside a box, sphere or capsule hits its far side (the exit distance);
- planes are one-sided: only rays coming from the +z side of the plane's frame hit, and a
  plane with positive ``size[0:2]`` is a finite rectangle (size 0 means infinite);
- a geom is hit only if ``active`` and its table alpha is non-zero. ``mj_ray`` tests the
  geom's alpha, or its material's alpha when it has a material; the table holds MuJoCo's
  visual colour (geom rgba, or the material's while the geom rgba is the default), so an
  alpha-0 geom with an opaque material is hit by ``mj_ray`` only: park with ``active``;
- hits farther than ``cfg.max_range`` count as misses: depth ``max_range``, id -1.

Colour is ``rgba[:3] * texture * shading``: a procedural texture evaluated at the hit point
in the geom's local frame (so the pattern moves with the object) and Lambert shading from a
key and a fill directional light plus ambient (normals face the camera: two-sided); see
``envs.shading``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import shading as S
from envs.camera import CameraConfig, camera_basis
from envs.raycast_core import decode, nearest
from envs.raycast_pallas import TileSpec, grid_keys
from envs.raytests import BOX, CAPSULE, PLANE, SPHERE, SUPPORTED_TYPES  # noqa: F401 (re-exported)
from envs.render_pallas import grid_render

KERNELS = ("scan", "pallas", "pallas-shade")  # the frame's kernel (module docstring)


def check_kernel(kernel) -> None:
    """Raises ValueError unless `kernel` is one of ``KERNELS``."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}.")


@dataclasses.dataclass(frozen=True)
class GeomTable:
    """Per-geom render data (a pytree; ``geom_type`` is static metadata).

    Attributes:
      geom_type: static tuple of G MuJoCo geom type ids (plane/sphere/capsule/box).
      size: (G, 3) float32 MuJoCo geom sizes.
      rgba: (G, 4) float32 base colour; alpha 0 makes the geom invisible.
      texture: (G, 4) float32 ``[kind (0 plain, 1 checker, 2 stripes), cycles per metre,
        contrast 0..1, phase]``.
      active: (G,) bool; inactive (parked) geoms are never hit.
      capacity: static, optional; per entry of ``SUPPORTED_TYPES`` the most visible geoms of
        that type a room shows (``render_capacity``): only the first that many visible geoms
        of the type are tested. None tests every geom. A room showing more is drawn wrong,
        so derive it from the rooms that will be rendered.
    Leaves may carry a leading room axis; ``table_axes`` gives the matching vmap axes.
    """

    geom_type: tuple[int, ...]
    size: jax.Array
    rgba: jax.Array
    texture: jax.Array
    active: jax.Array
    capacity: tuple[int, ...] | None = None

    @property
    def types(self) -> np.ndarray:
        return np.asarray(self.geom_type, np.int32)


jax.tree_util.register_dataclass(
    GeomTable, data_fields=["size", "rgba", "texture", "active"],
    meta_fields=["geom_type", "capacity"],
)


def geom_table_from_model(
    m: mujoco.MjModel, texture=None, active=None, size=None, rgba=None
) -> GeomTable:
    """Builds the table of a compiled model; overrides may carry a leading room axis.

    Args:
      m: compiled MuJoCo model whose geoms are all plane/sphere/capsule/box.
      texture: optional (..., G, 4) texture parameters (default plain).
      active: optional (..., G) bool (default all active).
      size: optional (..., G, 3) sizes (default ``m.geom_size``).
      rgba: optional (..., G, 4) colours (default: MuJoCo's visual geom/material rule).

    Returns:
      GeomTable.
    """
    types = tuple(int(t) for t in m.geom_type)
    bad = sorted({t for t in types if t not in SUPPORTED_TYPES})
    if bad:
        raise ValueError(f"unsupported geom types {bad}; use plane, sphere, capsule or box")
    g = m.ngeom
    if rgba is None:  # MuJoCo's visual rule: a non-default geom rgba overrides the material
        rgba = np.array(m.geom_rgba, np.float32)
        use_mat = (m.geom_matid >= 0) & np.all(rgba == np.float32([0.5, 0.5, 0.5, 1.0]), 1)
        rgba[use_mat] = m.mat_rgba[m.geom_matid[use_mat]]
    size = m.geom_size if size is None else size
    texture = np.zeros((g, 4), np.float32) if texture is None else texture
    active = np.ones((g,), bool) if active is None else active
    return GeomTable(
        geom_type=types,
        size=jnp.asarray(size, jnp.float32),
        rgba=jnp.asarray(rgba, jnp.float32),
        texture=jnp.asarray(texture, jnp.float32),
        active=jnp.asarray(active, bool),
    )


def table_axes(table: GeomTable) -> GeomTable:
    """vmap ``in_axes`` for a table: 0 for leaves with a leading room axis, else None."""
    ax = lambda x, nd: 0 if jnp.ndim(x) == nd + 1 else None
    return GeomTable(
        geom_type=table.geom_type,
        size=ax(table.size, 2),
        rgba=ax(table.rgba, 2),
        texture=ax(table.texture, 2),
        active=ax(table.active, 1),
        capacity=table.capacity,
    )


def raycast(geom_xpos, geom_xmat, table: GeomTable, origin, dirs, chunk=1):
    """Nearest visible geom along rays from one origin.

    Args:
      geom_xpos: (G, 3) world geom positions.
      geom_xmat: (G, 3, 3) or (G, 9) world geom rotations.
      table: GeomTable of one room (no room axis).
      origin: (3,) ray origin.
      dirs: (P, 3) unit ray directions.
      chunk: static candidates per scan step (None: each geom type in one broadcast).

    Returns:
      ``(dist (P,) float32, inf for a miss; geom_id (P,) int32, -1 for a miss)``.
    """
    dirs = jnp.asarray(dirs, jnp.float32)
    terms = (dirs[:, 0], dirs[:, 1], dirs[:, 2])
    return nearest(geom_xpos, geom_xmat, table, origin, jnp.eye(3), terms, 1.0, dirs.shape[:1],
                   chunk)


def grid_cast(geom_xpos, geom_xmat, table, pose, cfg, kernel="scan", chunk=1,
              tiles=TileSpec()):
    """``raycast`` over the camera's pixel grid, using that pixel rays are separable.

    The unnormalised ray of pixel (i, j) is ``x_j r + y_i u + f_px fwd``; in a geom frame
    each component is a per-column term plus a per-row term (one add per pixel).

    Args:
      kernel: static, one of ``KERNELS``: the search of "scan" (``chunk`` candidates per
        scan step) or the Pallas search (``tiles``) of "pallas" and "pallas-shade".

    Returns:
      dist (H, W) along the unit rays (inf on a miss), geom_id (H, W), unit dirs (H, W, 3).
    """
    check_kernel(kernel)
    h, w = cfg.height, cfg.width
    basis = camera_basis(pose)
    right, up, fwd = basis
    xj = jnp.asarray(np.arange(w, dtype=np.float32) + 0.5 - w / 2)[None, :]  # (1, W)
    yi = -jnp.asarray(np.arange(h, dtype=np.float32) + 0.5 - h / 2)[:, None]  # (H, 1)
    fpx = jnp.float32(cfg.focal_px)
    dworld = tuple(xj * right[a] + yi * up[a] + fpx * fwd[a] for a in range(3))
    norm2 = xj * xj + yi * yi + fpx * fpx
    if kernel != "scan":  # experimental: one Pallas kernel (envs.raycast_pallas)
        key, ids, mask = grid_keys(geom_xpos, geom_xmat, table, pose[:3], basis, h, w,
                                   cfg.focal_px, tiles.tile, tiles.cull)
        t, gid = decode(key, ids, mask)
    else:
        t, gid = nearest(geom_xpos, geom_xmat, table, pose[:3], basis, (xj, yi, fpx), norm2,
                         (h, w), chunk)
    norm = jnp.sqrt(norm2)
    dirs = jnp.stack(dworld, axis=-1) / norm[..., None]
    return t * norm, gid, dirs


def render(geom_xpos, geom_xmat, table: GeomTable, pose, cfg: CameraConfig, kernel="scan",
           chunk=1, tiles=TileSpec()):
    """Renders one room.

    Args:
      geom_xpos: (G, 3) world geom positions (``mjx.Data.geom_xpos``).
      geom_xmat: (G, 3, 3) or (G, 9) world geom rotations.
      table: GeomTable of this room (no room axis).
      pose: (5,) camera pose ``(x, y, z, yaw, pitch)``.
      cfg: static camera configuration.
      kernel: static, one of ``KERNELS`` (module docstring): "scan" (default), "pallas" or
        "pallas-shade".
      chunk: static, the scan kernel's candidates per scan step (None: a whole geom type at
        once; ignored by the Pallas kernels). On an H100 4 rendered fastest of 1 and 4, on
        the CPU 1 (``cavr bench render --chunks 1,4``).
      tiles: static ``TileSpec`` of the Pallas kernels (ignored by the scan kernel).

    Returns:
      dict with depth (H, W) float32 metres along the ray (``max_range`` on a miss),
      rgb (H, W, 3) uint8, geom_id (H, W) int32 (-1 on a miss) and normal (H, W, 3)
      float32 world normals facing the camera (zero on a miss).
    """
    check_kernel(kernel)
    if kernel == "pallas-shade":  # the whole frame in one Pallas kernel
        return grid_render(geom_xpos, geom_xmat, table, pose, cfg, tiles.tile, tiles.cull)
    h, w = cfg.height, cfg.width
    pose = jnp.asarray(pose, jnp.float32)
    origin = pose[:3]
    t, gid, dirs = grid_cast(geom_xpos, geom_xmat, table, pose, cfg, kernel, chunk, tiles)
    t, gid, dirs = t.reshape(-1), gid.reshape(-1), dirs.reshape(-1, 3)
    hit = t <= cfg.max_range
    gid = jnp.where(hit, gid, -1)
    depth = jnp.where(hit, t, jnp.float32(cfg.max_range))
    # Deferred shading: gather only the winning geom of each pixel.
    g = jnp.maximum(gid, 0)
    pos = jnp.asarray(geom_xpos, jnp.float32)[g]
    rot = jnp.asarray(geom_xmat, jnp.float32).reshape(-1, 3, 3)[g]
    point = origin + jnp.where(hit, t, 0.0)[:, None] * dirs
    q = jnp.einsum("pcl,pc->pl", rot, point - pos, precision="highest")
    size = table.size[g]
    n_local, in_face = S.surface(q, size, jnp.asarray(table.types)[g])
    normal = jnp.einsum("pcl,pl->pc", rot, n_local, precision="highest")
    normal = S.face_camera(normal, dirs)
    shade = S.lambert(normal)
    colour = table.rgba[g, :3] * (S.texture(q, in_face, table.texture[g]) * shade)[:, None]
    colour = jnp.where(hit[:, None], colour, jnp.asarray(S.BACKGROUND, jnp.float32))
    rgb = S.to_rgb(colour)
    return {
        "depth": depth.reshape(h, w),
        "rgb": rgb.reshape(h, w, 3),
        "geom_id": gid.reshape(h, w).astype(jnp.int32),
        "normal": jnp.where(hit[:, None], normal, 0.0).reshape(h, w, 3),
    }


def render_batch(geom_xpos, geom_xmat, table: GeomTable, pose, cfg: CameraConfig,
                 kernel="scan", chunk=1, tiles=TileSpec()):
    """Renders B rooms: ``vmap(render, in_axes=(0, 0, table_axes(table), 0, None))``.

    Args:
      geom_xpos: (B, G, 3); geom_xmat: (B, G, 3, 3) or (B, G, 9); pose: (B, 5).
      table: GeomTable whose leaves may or may not carry the room axis B.
      cfg: static camera configuration; kernel, chunk, tiles: static, as in ``render``.

    Returns:
      dict of ``render``'s outputs with a leading B axis.
    """
    fn = functools.partial(render, kernel=kernel, chunk=chunk, tiles=tiles)
    return jax.vmap(fn, in_axes=(0, 0, table_axes(table), 0, None))(
        geom_xpos, geom_xmat, table, pose, cfg
    )
