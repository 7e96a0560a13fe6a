"""Pinhole camera of the simulator: the ``envs`` side of ``docs/CONVENTIONS.md``.

A pose is ``(x, y, z, yaw, pitch)`` (float32): camera position in the world, yaw about +z
(yaw = 0 looks along +x) and pitch (positive looks up). The camera-to-world rotation has
columns right, up, backward (MuJoCo's camera looks along its -z axis). Pixel (row i,
column j) looks along ``d_cam = (j + 0.5 - W/2, -(i + 0.5 - H/2), -f_px)`` in camera axes;
depth is the distance along the unit world ray.

The agent (``cavr_jax``) implements the same conventions independently; never import this
module from there.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera configuration (hashable; a pytree with no leaves, so jit treats it static).

    Attributes:
      resolution: image side in pixels (square images, ``H = W = resolution``).
      fovy_deg: vertical field of view in degrees.
      max_range: depth given to rays that hit nothing (metres).
    """

    resolution: int = 64
    fovy_deg: float = 90.0
    max_range: float = 20.0

    def __post_init__(self):
        if int(self.resolution) <= 0:
            raise ValueError(f"resolution must be positive, got {self.resolution}")
        if not 0.0 < float(self.fovy_deg) < 180.0:
            raise ValueError(f"fovy_deg must be in (0, 180), got {self.fovy_deg}")
        if float(self.max_range) <= 0.0:
            raise ValueError(f"max_range must be positive, got {self.max_range}")

    @property
    def height(self) -> int:
        return int(self.resolution)

    @property
    def width(self) -> int:
        return int(self.resolution)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, ``(H / 2) / tan(fovy / 2)``."""
        return (self.height / 2.0) / math.tan(math.radians(self.fovy_deg) / 2.0)


jax.tree_util.register_dataclass(
    CameraConfig, data_fields=[], meta_fields=["resolution", "fovy_deg", "max_range"]
)


def camera_rotation(pose: jax.Array) -> jax.Array:
    """Camera-to-world rotation ``R = [right | up | backward]``.

    Args:
      pose: (5,) ``(x, y, z, yaw, pitch)``.

    Returns:
      (3, 3) float32 rotation whose columns are right, up and backward (= -forward).
    """
    pose = jnp.asarray(pose, jnp.float32)
    yaw, pitch = pose[3], pose[4]
    cy, sy, cp, sp = jnp.cos(yaw), jnp.sin(yaw), jnp.cos(pitch), jnp.sin(pitch)
    fwd = jnp.stack([cp * cy, cp * sy, sp])
    right = jnp.stack([sy, -cy, jnp.zeros_like(sy)])
    up = jnp.cross(right, fwd)
    return jnp.stack([right, up, -fwd], axis=1)


def camera_basis(pose: jax.Array) -> jax.Array:
    """(3, 3) float32 rows right, up, forward (world vectors) of the camera at `pose`: the
    basis of the ray caster's separable pixel rays ``x_j right + y_i up + f_px forward``."""
    rot = camera_rotation(pose)
    return jnp.stack([rot[:, 0], rot[:, 1], -rot[:, 2]])


def pixel_directions_camera(cfg: CameraConfig) -> np.ndarray:
    """Unit ray directions of every pixel in camera axes (a trace-time constant).

    Args:
      cfg: camera configuration.

    Returns:
      (H, W, 3) float32 numpy array, ``d_cam / |d_cam|``.
    """
    h, w = cfg.height, cfg.width
    j = np.arange(w, dtype=np.float64) + 0.5 - w / 2.0
    i = np.arange(h, dtype=np.float64) + 0.5 - h / 2.0
    jj, ii = np.meshgrid(j, i, indexing="xy")
    d = np.stack([jj, -ii, np.full_like(jj, -cfg.focal_px)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d.astype(np.float32)


def ray_directions_world(pose: jax.Array, cfg: CameraConfig) -> tuple[jax.Array, jax.Array]:
    """World rays of every pixel.

    Args:
      pose: (5,) ``(x, y, z, yaw, pitch)``.
      cfg: camera configuration.

    Returns:
      ``(dirs, origin)``: dirs (H, W, 3) float32 unit vectors ``R @ d_cam / |d_cam|``;
      origin (3,) float32 camera position, shared by all pixels.
    """
    pose = jnp.asarray(pose, jnp.float32)
    rot = camera_rotation(pose)
    dirs = jnp.einsum("hwk,ck->hwc", jnp.asarray(pixel_directions_camera(cfg)), rot,
                      precision="highest")
    return dirs, pose[:3]


def backproject(depth: jax.Array, pose: jax.Array, cfg: CameraConfig) -> jax.Array:
    """World points of a ray-depth image, ``cam_pos + depth * dir``.

    Args:
      depth: (H, W) float32 distance along each ray.
      pose: (5,) camera pose.
      cfg: camera configuration.

    Returns:
      (H, W, 3) float32 world points.
    """
    dirs, origin = ray_directions_world(pose, cfg)
    return origin + depth[..., None] * dirs
