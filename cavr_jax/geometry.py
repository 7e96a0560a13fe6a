"""Camera geometry: intrinsics, depth -> egocentric -> geocentric points.

Implements exactly the model of ``docs/CONVENTIONS.md``:

- ``pose = (x, y, z, yaw, pitch)``: camera position, yaw about +z (0 looks along +x),
  pitch positive looks up.
- forward ``f = (cos p cos y, cos p sin y, sin p)``, right ``r = (sin y, -cos y, 0)``,
  up ``u = r x f``; camera-to-world rotation ``R = [r | u | -f]`` (the camera looks along
  its -z axis).
- pixel (row i, column j) looks along ``d_cam = (j + 0.5 - W/2, -(i + 0.5 - H/2), -f_px)``,
  ``f_px = (H / 2) / tan(fovy / 2)``.
- depth is the distance along the ray: ``world = cam_pos + depth * R @ d_cam / |d_cam|``.

Every function works on one frame; batch with ``jax.vmap`` (``Intrinsics`` is static: pass
it with ``in_axes=None`` or close over it).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
from jax import Array


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Static pinhole intrinsics (hashable, usable as a jit static argument).

    Attributes:
      width: image width W in pixels.
      height: image height H in pixels (CONVENTIONS: square images, H = W).
      fovy_deg: vertical field of view in degrees.
      max_range: depth value a ray that hits nothing gets (metres).
    """

    width: int = 64
    height: int = 64
    fovy_deg: float = 90.0
    max_range: float = 20.0

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, ``(H / 2) / tan(fovy / 2)``."""
        return (self.height / 2.0) / math.tan(math.radians(self.fovy_deg) / 2.0)


def camera_axes(pose: Array) -> tuple[Array, Array, Array]:
    """Camera right, up and forward unit vectors in world axes.

    Args:
      pose: (5,) ``(x, y, z, yaw, pitch)``.

    Returns:
      ``(r, u, f)``, each (3,).
    """
    yaw, pitch = pose[3], pose[4]
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    f = jnp.stack([cp * cy, cp * sy, sp])
    r = jnp.stack([sy, -cy, jnp.zeros_like(sy)])
    u = jnp.cross(r, f)
    return r, u, f


def camera_rotation(pose: Array) -> Array:
    """Camera-to-world rotation ``R = [r | u | -f]``.

    Args:
      pose: (5,) ``(x, y, z, yaw, pitch)``.

    Returns:
      (3, 3) rotation whose columns are right, up, backward in world axes.
    """
    r, u, f = camera_axes(pose)
    return jnp.stack([r, u, -f], axis=1)


def ray_directions_camera(intr: Intrinsics) -> Array:
    """Unit ray direction of every pixel in camera axes.

    Args:
      intr: static intrinsics.

    Returns:
      (H, W, 3) float32, ``d_cam / |d_cam|``.
    """
    h, w = intr.height, intr.width
    j = jnp.arange(w, dtype=jnp.float32) + 0.5 - w / 2.0
    i = jnp.arange(h, dtype=jnp.float32) + 0.5 - h / 2.0
    jj, ii = jnp.meshgrid(j, i, indexing="xy")  # (H, W) each
    d = jnp.stack([jj, -ii, jnp.full_like(jj, -intr.focal_px)], axis=-1)
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def depth_to_egocentric(depth: Array, intr: Intrinsics) -> Array:
    """Back-project a ray-depth frame to points in camera axes.

    Args:
      depth: (H, W) float32 distance along each pixel's ray (metres).
      intr: static intrinsics.

    Returns:
      (H, W, 3) float32 points in camera axes (x right, y up, z backward).
    """
    return depth.astype(jnp.float32)[..., None] * ray_directions_camera(intr)


def egocentric_to_geocentric(points_cam: Array, pose: Array) -> Array:
    """Transform camera-axis points to world points.

    Args:
      points_cam: (..., 3) points in camera axes.
      pose: (5,) camera pose.

    Returns:
      (..., 3) world points ``cam_pos + R @ p``.
    """
    rot = camera_rotation(pose.astype(jnp.float32))
    world = jnp.einsum("ij,...j->...i", rot, points_cam, precision="highest")
    return world + pose[:3].astype(jnp.float32)


def depth_to_world(depth: Array, pose: Array, intr: Intrinsics) -> Array:
    """Back-project a ray-depth frame to world points.

    Args:
      depth: (H, W) float32 ray depth.
      pose: (5,) camera pose.
      intr: static intrinsics.

    Returns:
      (H, W, 3) float32 world points (computed for every pixel; see ``valid_depth``).
    """
    return egocentric_to_geocentric(depth_to_egocentric(depth, intr), pose)


def valid_depth(depth: Array, max_range: float | Array) -> Array:
    """Pixels whose depth is a real return.

    Args:
      depth: (H, W) ray depth.
      max_range: scalar (may be traced); misses carry ``depth == max_range``.

    Returns:
      (H, W) bool, ``isfinite(depth) & 0 < depth < max_range``.
    """
    return jnp.isfinite(depth) & (depth > 0.0) & (depth < max_range)
