"""The batched MJX model: one template per family, filled per episode through model fields.

`with_fields(template, fields)` returns the template with one episode's slot fields written
in; under `jax.vmap` over episodes it is a batch of rooms served by one compiled program.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from envs.quiet_mjx import mjx

from envs import template as tp

MODEL_FIELDS = ("geom_size", "geom_pos", "geom_quat", "geom_rgba", "geom_rbound", "body_pos",
                "body_quat", "body_mass", "body_inertia")


@functools.lru_cache(maxsize=None)
def template(family: str) -> mjx.Model:
    """The family's template on the default device (cached; safe to call inside a trace)."""
    m, _ = tp.template_model(family)
    with jax.ensure_compile_time_eval():
        return mjx.put_model(m)


def device_fields(fields: dict) -> dict:
    """The model fields of one episode (or a batch) as float32 device arrays."""
    return {k: jnp.asarray(np.asarray(fields[k]), jnp.float32) for k in MODEL_FIELDS}


def with_fields(mx: mjx.Model, fields: dict) -> mjx.Model:
    """`mx` with one episode's slot fields written in (traced; vmap over episodes)."""
    return mx.replace(**{k: fields[k] for k in MODEL_FIELDS})


def kinematics(mx: mjx.Model, fields: dict, qpos: jax.Array):
    """Forward kinematics of one episode: (geom_xpos (G, 3), geom_xmat (G, 3, 3), xpos)."""
    m = with_fields(mx, fields)
    d = mjx.make_data(m).replace(qpos=qpos)
    d = mjx.kinematics(m, d)
    return d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), d.xpos


@functools.lru_cache(maxsize=None)
def batched_kinematics(family: str):
    """jit(vmap(kinematics)) for a family: (fields batch, qpos batch) -> per-room poses."""
    mx = template(family)
    return jax.jit(jax.vmap(functools.partial(kinematics, mx)))


def c_kinematics(family: str, fields: dict, qpos: np.ndarray):
    """MuJoCo C forward kinematics of the standalone scene (the reference)."""
    m = mujoco.MjModel.from_xml_string(tp.template_xml(family, fields))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    return d.geom_xpos.copy(), d.geom_xmat.reshape(-1, 3, 3).copy()
