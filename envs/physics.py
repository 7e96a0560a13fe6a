"""Batched physics with MJX: settling objects placed on surfaces, for many rooms at once.

`settle(mx, fields, qpos, steps)` steps one room with `mjx.step`, holding drawers, doors and
parked object slots still after every step (they are kinematic in this simulator), and
returns the settled configuration and a validity flag (finite, above the floor, inside the
rooms, at rest). Under `jax.vmap` over rooms it is one compiled program for a whole batch;
the step function's put-down uses it, and `tests/test_physics.py` checks it against the
generator's MuJoCo C settling (`envs.settle`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from envs.quiet_mjx import mjx

from envs import mjx_model
from envs import template as tp
from envs.batching import per_room
from envs.settle import FLOOR_TOLERANCE, MAX_FINAL_SPEED

DEFAULT_STEPS = 300  # 1.5 s at the template's 5 ms timestep


@functools.lru_cache(maxsize=None)
def _index(family: str):
    m, lay = tp.template_model(family)
    obj_q = lay.obj_qpos[:, None] + np.arange(7)  # (N, 7)
    obj_v = np.array([m.jnt_dofadr[np.flatnonzero(m.jnt_qposadr == a)[0]] for a in lay.obj_qpos])
    obj_v = obj_v[:, None] + np.arange(6)  # (N, 6)
    open_q = lay.openable_qpos
    open_v = np.array([m.jnt_dofadr[np.flatnonzero(m.jnt_qposadr == a)[0]] for a in open_q])
    return lay, obj_q, obj_v, np.asarray(open_q), open_v  # numpy: safe to cache across traces


def hold_masks(family: str, obj_active: jax.Array):
    """(nq,), (nv,) bool masks of what is held still: openables and inactive object slots."""
    m, _ = tp.template_model(family)
    lay, obj_q, obj_v, open_q, open_v = _index(family)
    hq = jnp.zeros(m.nq, bool).at[open_q].set(True)
    hv = jnp.zeros(m.nv, bool).at[open_v].set(True)
    hq = hq.at[obj_q].set(jnp.broadcast_to(~obj_active[:, None], obj_q.shape))
    hv = hv.at[obj_v].set(jnp.broadcast_to(~obj_active[:, None], obj_v.shape))
    return hq, hv


def settle(family: str, mx: mjx.Model, fields: dict, qpos: jax.Array, obj_active: jax.Array,
           steps: int = DEFAULT_STEPS):
    """Settles one room. Returns (qpos, valid, max_speed).

    Args:
      family: template family.
      mx: `mjx_model.template(family)` (fetched outside any trace).
      fields: the room's model fields (`mjx_model.device_fields`) plus `room_rects` (R, 4).
      qpos: (nq,) placed configuration.
      obj_active: (N,) bool, object slots that take part (others are held where they are).
      steps: static number of physics steps.
    """
    m = mjx_model.with_fields(mx, fields)
    hq, hv = hold_masks(family, obj_active)
    d0 = per_room(mjx.make_data(m).replace(qpos=qpos), qpos)

    def body(d, _):
        with jax.default_matmul_precision("highest"):  # MJX's dots: f32, not TF32, on a GPU
            d = mjx.step(m, d)
        d = d.replace(qpos=jnp.where(hq, qpos, d.qpos), qvel=jnp.where(hv, 0.0, d.qvel))
        return d, None

    d, _ = jax.lax.scan(body, d0, None, length=steps)
    _, obj_q, obj_v, _, _ = _index(family)
    pos = d.qpos[obj_q[:, :3]]
    speed = jnp.linalg.norm(d.qvel[obj_v[:, :3]], axis=-1)
    rects = fields["room_rects"]
    x, y = pos[:, 0:1], pos[:, 1:2]
    inside = ((x >= rects[:, 0]) & (x <= rects[:, 2]) & (y >= rects[:, 1])
              & (y <= rects[:, 3])).any(-1)
    finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
    ok = finite & jnp.all(~obj_active | ((pos[:, 2] > -FLOOR_TOLERANCE) & inside
                                         & (speed < MAX_FINAL_SPEED)))
    return d.qpos, ok, jnp.max(jnp.where(obj_active, speed, 0.0))


@functools.lru_cache(maxsize=None)
def batched_settle(family: str, steps: int = DEFAULT_STEPS):
    """jit(vmap(settle)) over rooms: (fields, qpos, obj_active) -> (qpos, valid, max_speed)."""
    mx = mjx_model.template(family)
    return jax.jit(jax.vmap(functools.partial(settle, family, mx, steps=steps)))
