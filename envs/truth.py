"""Ground-truth object states (the metrics' input) from one scene's fields and a qpos.

The tracked objects of a room are its object slots followed by its openable slots, so a
room's state has `objects + slides + hinges` rows. Works on NumPy or JAX arrays (jnp
functions), so the same code serves the generator and the jitted episode program.
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import objects
from envs.template import Layout


def quat_to_mat(q):
    """(..., 4) (w, x, y, z) -> (..., 3, 3); normalises first."""
    q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    return objects.quat_to_mat(q, jnp)


def object_poses(layout: Layout, qpos):
    """Object centres (N, 3) and orientations (N, 4) from qpos."""
    adr = jnp.asarray(layout.obj_qpos)
    pos = qpos[adr[:, None] + jnp.arange(3)]
    quat = qpos[adr[:, None] + 3 + jnp.arange(4)]
    return pos, quat


def openness(layout: Layout, fields: dict, qpos):
    """(O,) openness of every openable slot in [0, 1] (0 for unused slots)."""
    qmax = fields["open_qmax"]
    q = qpos[jnp.asarray(layout.openable_qpos)]
    return jnp.where(fields["open_valid"], q / jnp.where(qmax == 0, 1.0, qmax), 0.0)


def metric_state(layout: Layout, fields: dict, qpos, broken=None) -> dict:
    """The metrics' per-object dict for one room at `qpos`.

    Args:
      layout: the template layout.
      fields: one scene's fields (`SceneFields.as_dict()` or its device arrays).
      qpos: (nq,) configuration.
      broken: optional (N,) bool, objects broken (RoomR's energy 1).
    """
    n, o = layout.cap.objects, layout.num_openables
    pos, quat = object_poses(layout, qpos)
    rot = quat_to_mat(quat)
    eye = jnp.broadcast_to(jnp.eye(3), (o, 3, 3))
    missing = jnp.zeros(n, bool) if broken is None else broken
    return {
        "center": jnp.concatenate([pos, jnp.zeros((o, 3))], 0),
        "rotation": jnp.concatenate([rot, eye], 0),
        "half_extents": jnp.concatenate([fields["obj_half"], jnp.full((o, 3), 0.1)], 0),
        "openness": jnp.concatenate([jnp.zeros(n), openness(layout, fields, qpos)], 0),
        "pickupable": jnp.concatenate([jnp.ones(n, bool), jnp.zeros(o, bool)], 0),
        "has_openness": jnp.concatenate([jnp.zeros(n, bool), jnp.ones(o, bool)], 0),
        "missing": jnp.concatenate([missing, jnp.zeros(o, bool)], 0),
        "valid": jnp.concatenate([fields["obj_valid"], fields["open_valid"]], 0),
    }
