"""Sensor and actuation noise: what a real RGB-D camera and a real base would give the agent.

Every parameter is traced (a sweep over one is one vmapped program) and every draw comes from
a key the episode program derives from the episode's key, so the same seed gives the same
noisy run bitwise. At zero, every model returns its input unchanged (`x + 0 * n` and a gain
of `exp(0) = 1`), so a noiseless run gives today's results byte for byte. The noise reaches
the agent's observations only: the simulator's state and the metrics' ground truth are
computed from the exact frames and poses (the one exception, `move_noise`, moves the agent's
true position, which the metrics do not read).

Depth (`depth_noise`, a scale: 1 is a Kinect v1; `depth_dropout`, a probability):
- axial noise after Nguyen, Izadi and Lovell, "Modeling Kinect Sensor Noise for Improved 3D
  Reconstruction and Tracking" (3DIMPVT 2012), eq. 5-6: sigma(z, theta) = 0.0012 +
  0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2 metres, growing with
  distance squared and with the angle theta between the ray and the surface normal (from the
  frame's own back-projected neighbours), times `depth_noise`; applied to the ray depth;
- quantisation of a structured-light disparity (Khoshelham and Elberink, "Accuracy and
  Resolution of Kinect Depth Data for Indoor Mapping Applications", Sensors 2012): steps of
  0.00287 z^2 metres (1/8 pixel of disparity, 580 px focal length, 7.5 cm baseline), times
  `depth_noise`;
- missing pixels (depth 0, which the agent treats as no return): with probability
  `depth_dropout`, each pixel at a grazing angle (theta > 75 deg) or on a depth edge (a
  4-neighbour more than 10% nearer or farther).
Colour (`rgb_noise`, `exposure_change`): per-pixel Gaussian noise of `rgb_noise` x 255 per
  channel; one exposure gain exp(N(0, e)) and per-channel white balance exp(N(0, e / 2)) per
  episode, applied to every unshuffle-stage frame (the walkthrough keeps gain 1).
Pose (`pose_drift`, `heading_drift`, `move_noise`):
- the pose reading drifts: a random walk added to the believed position (N(0, pose_drift)
  metres per axis per step) and heading (N(0, heading_drift) degrees per step), from zero at
  the start of each stage (the agent is told its start pose);
- a move lands `move_noise` metres (N per axis) off its lattice cell, unless that spot is
  blocked; the agent believes the commanded cell (dead reckoning): its reading is the
  lattice position plus drift, the renderer and the collision test use the true position.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.camera import CameraConfig, pixel_directions_camera

NOISE_NAMES = ("depth_noise", "depth_dropout", "rgb_noise", "exposure_change", "pose_drift",
               "heading_drift", "move_noise")
GRAZING_DEG = 75.0  # a pixel at a larger angle to its surface's normal may be missing
EDGE_JUMP = 0.10  # a 4-neighbour this much (relative) nearer or farther makes a depth edge
QUANT_PER_M2 = 0.00287  # m of disparity step per m^2 of depth (Khoshelham and Elberink 2012)
NOISE_SALT = 0x5E45  # folded into the episode key for the noise keys (other draws untouched)


class SensorNoise(NamedTuple):
    """Traced noise levels (scalars; zero everywhere is the exact sensor)."""

    depth_noise: jax.Array
    depth_dropout: jax.Array
    rgb_noise: jax.Array
    exposure_change: jax.Array
    pose_drift: jax.Array
    heading_drift: jax.Array
    move_noise: jax.Array


def no_noise() -> SensorNoise:
    return SensorNoise(*(jnp.float32(0.0) for _ in NOISE_NAMES))


def incidence_and_edges(depth: jax.Array, cfg: CameraConfig) -> tuple[jax.Array, jax.Array]:
    """(theta (H, W) radians between each pixel's ray and its surface normal, estimated from
    the back-projected 4-neighbours; edge (H, W) bool, a neighbour's depth differs by more
    than `EDGE_JUMP` of this one's)."""
    d_cam = jnp.asarray(pixel_directions_camera(cfg))
    pts = depth[..., None] * d_cam
    pad = jnp.pad(pts, ((1, 1), (1, 1), (0, 0)), mode="edge")
    du = pad[1:-1, 2:] - pad[1:-1, :-2]
    dv = pad[2:, 1:-1] - pad[:-2, 1:-1]
    n = jnp.cross(du, dv)
    norm = jnp.linalg.norm(n, axis=-1)
    cos = jnp.abs(jnp.sum(n * d_cam, -1)) / jnp.maximum(norm, 1e-12)
    theta = jnp.where(norm > 0, jnp.arccos(jnp.clip(cos, 0.0, 1.0)), 0.0)
    dp = jnp.pad(depth, 1, mode="edge")
    nb = jnp.stack([dp[:-2, 1:-1], dp[2:, 1:-1], dp[1:-1, :-2], dp[1:-1, 2:]])
    edge = jnp.any(jnp.abs(nb - depth) > EDGE_JUMP * depth, axis=0)
    return theta, edge


def axial_sigma(z: jax.Array, theta: jax.Array) -> jax.Array:
    """Nguyen et al. (2012) axial noise, metres, at depth `z` and incidence angle `theta`."""
    z = jnp.maximum(z, 1e-3)
    theta = jnp.minimum(theta, np.deg2rad(89.0))
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 / jnp.sqrt(z) * theta ** 2 / (
        jnp.pi / 2 - theta) ** 2


def noisy_depth(key, depth: jax.Array, noise: SensorNoise, cfg: CameraConfig) -> jax.Array:
    """The depth frame a structured-light sensor returns for the exact `depth` (misses stay
    misses; missing pixels are 0)."""
    k_n, k_d = jax.random.split(key)
    ret = depth < cfg.max_range
    theta, edge = incidence_and_edges(depth, cfg)
    s = noise.depth_noise
    z = depth + s * axial_sigma(depth, theta) * jax.random.normal(k_n, depth.shape)
    step = s * QUANT_PER_M2 * depth * depth
    z = jnp.where(step > 0, jnp.round(z / jnp.maximum(step, 1e-12)) * step, z)
    lost = (jax.random.uniform(k_d, depth.shape) < noise.depth_dropout) & (
        (theta > np.deg2rad(GRAZING_DEG)) | edge)
    z = jnp.where(lost, 0.0, jnp.maximum(z, 0.0))
    return jnp.where(ret, z, depth).astype(jnp.float32)


def exposure(key, noise: SensorNoise) -> jax.Array:
    """(3,) per-channel gain of one episode's unshuffle stage: exposure x white balance."""
    k_g, k_w = jax.random.split(key)
    e = noise.exposure_change
    return jnp.exp(e * jax.random.normal(k_g, ()) + 0.5 * e * jax.random.normal(k_w, (3,)))


def noisy_rgb(key, rgb: jax.Array, gain: jax.Array, noise: SensorNoise) -> jax.Array:
    """`rgb` (H, W, 3) uint8 under `gain` (3,) and per-pixel Gaussian noise."""
    x = rgb.astype(jnp.float32) * gain + 255.0 * noise.rgb_noise * jax.random.normal(
        key, rgb.shape)
    return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


def drift_step(key, drift: jax.Array, noise: SensorNoise) -> jax.Array:
    """(3,) drift (dx, dy m, dyaw rad) of the pose reading after one more step."""
    sd = jnp.stack([noise.pose_drift, noise.pose_drift, jnp.deg2rad(noise.heading_drift)])
    return drift + sd * jax.random.normal(key, (3,))


def pose_reading(pose: jax.Array, drift: jax.Array, noise: SensorNoise,
                 lattice: float) -> jax.Array:
    """(5,) the agent's reading of the true camera pose: with `move_noise`, the lattice cell
    it believes it reached, plus the drift."""
    xy = jnp.where(noise.move_noise > 0, jnp.round(pose[:2] / lattice) * lattice, pose[:2])
    return jnp.concatenate([xy + drift[:2], pose[2:3], pose[3:4] + drift[2], pose[4:]])


def move_offset(key, noise: SensorNoise) -> jax.Array:
    """(2,) where a move lands relative to its lattice cell."""
    return noise.move_noise * jax.random.normal(key, (2,))


def observe(key, obs, gain: jax.Array, drift: jax.Array, noise: SensorNoise,
            cfg: CameraConfig, lattice: float):
    """The agent's noisy `envs.env.Observation` of the exact `obs` (`gain` (3,): the stage's
    colour gain, ones in the walkthrough; `drift` (3,): the reading's drift so far)."""
    k_d, k_c = jax.random.split(key)
    return obs.replace(depth=noisy_depth(k_d, obs.depth, noise, cfg),
                       rgb=noisy_rgb(k_c, obs.rgb, gain, noise),
                       pose=pose_reading(obs.pose, drift, noise, lattice))
