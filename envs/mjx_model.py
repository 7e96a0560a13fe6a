"""The batched MJX model: one template per family, filled per episode through model fields.

`with_fields(template, fields)` returns the template with one episode's slot fields written
in; under `jax.vmap` over episodes it is a batch of rooms served by one compiled program.
"""

from __future__ import annotations

import copy
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from envs.quiet_mjx import mjx
from mujoco.mjx._src import math as mjm  # mjx.kinematics' own arithmetic
from mujoco.mjx._src import support as mjx_support

from envs import template as tp

MODEL_FIELDS = ("geom_size", "geom_pos", "geom_quat", "geom_rgba", "geom_rbound", "body_pos",
                "body_quat", "body_mass", "body_inertia")


@functools.lru_cache(maxsize=None)
def template(family: str) -> mjx.Model:
    """The family's template on the default device (cached; safe to call inside a trace)."""
    m, lay = tp.template_model(family)
    m = copy.copy(m)
    # An object's mass is its collision box's, centred on the object's frame: what MuJoCo's
    # compiler gives every scene (`template_xml` with the scene's fields). The bare template's
    # placeholder geoms would put its inertial frame 30 m below the body, and the body's
    # inertial frame is not among the per-scene fields, so set it here.
    m.body_ipos[lay.obj_bodies] = 0.0
    m.body_iquat[lay.obj_bodies] = (1.0, 0.0, 0.0, 0.0)
    with jax.ensure_compile_time_eval():
        return mjx.put_model(m)


def device_fields(fields: dict) -> dict:
    """The model fields of one episode (or a batch) as float32 device arrays."""
    return {k: jnp.asarray(np.asarray(fields[k]), jnp.float32) for k in MODEL_FIELDS}


def with_fields(mx: mjx.Model, fields: dict) -> mjx.Model:
    """`mx` with one episode's slot fields written in (traced; vmap over episodes)."""
    return mx.replace(**{k: fields[k] for k in MODEL_FIELDS})


def mjx_kinematics(mx: mjx.Model, fields: dict, qpos: jax.Array):
    """`mjx.kinematics` of one episode: (geom_xpos (G, 3), geom_xmat (G, 3, 3), xpos)."""
    m = with_fields(mx, fields)
    d = mjx.make_data(m).replace(qpos=qpos)
    with jax.default_matmul_precision("highest"):  # f32 dots, not a GPU's TF32
        d = mjx.kinematics(m, d)
    return d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), d.xpos


def _joint_layout(mx: mjx.Model):
    """Static per-body joint layout for `kinematics`, or None where the model has a body
    that is not a child of the world with exactly one free, slide or hinge joint."""
    bodies = np.arange(1, mx.nbody)
    parent, jntnum = np.asarray(mx.body_parentid), np.asarray(mx.body_jntnum)
    if np.any(parent[bodies] != 0) or np.any(jntnum[bodies] != 1) or mx.nmocap:
        return None
    jnt = np.asarray(mx.body_jntadr)[bodies]
    kind = np.asarray(mx.jnt_type)[jnt]
    free, slide, hinge = (kind == t for t in (mujoco.mjtJoint.mjJNT_FREE,
                                               mujoco.mjtJoint.mjJNT_SLIDE,
                                               mujoco.mjtJoint.mjJNT_HINGE))
    if not np.all(free | slide | hinge):
        return None
    qadr = np.asarray(mx.jnt_qposadr)[jnt]
    return {name: (np.flatnonzero(mask), jnt[mask], qadr[mask])
            for name, mask in (("free", free), ("slide", slide), ("hinge", hinge))}


def _flat_kinematics(mx: mjx.Model, fields: dict, qpos: jax.Array, lay: dict):
    m = with_fields(mx, fields)
    rot, qmul = jax.vmap(mjm.rotate), jax.vmap(mjm.quat_mul)
    # the world body, then its children placed in its frame (mjx's body tree, depth 1)
    wpos, wquat = m.body_pos[0], m.body_quat[0]
    pos = wpos + jax.vmap(mjm.rotate, in_axes=(0, None))(m.body_pos[1:], wquat)
    quat = jax.vmap(mjm.quat_mul, in_axes=(None, 0))(wquat, m.body_quat[1:])
    b, _, qa = lay["free"]
    p_free = qpos[qa[:, None] + np.arange(3)]
    q_free = jax.vmap(mjm.normalize)(qpos[qa[:, None] + 3 + np.arange(4)])
    b_s, j, qa = lay["slide"]
    axis = rot(m.jnt_axis[j], quat[b_s])
    p_slide = pos[b_s] + axis * (qpos[qa] - m.qpos0[qa])[:, None]
    b_h, j, qa = lay["hinge"]
    anchor = rot(m.jnt_pos[j], quat[b_h]) + pos[b_h]
    qloc = jax.vmap(mjm.axis_angle_to_quat)(m.jnt_axis[j], qpos[qa] - m.qpos0[qa])
    q_hinge = qmul(quat[b_h], qloc)
    p_hinge = anchor - rot(m.jnt_pos[j], q_hinge)  # off-center rotation
    pos = pos.at[b].set(p_free).at[b_s].set(p_slide).at[b_h].set(p_hinge)
    quat = quat.at[b].set(q_free).at[b_h].set(q_hinge)
    xpos = jnp.concatenate([wpos[None], pos])
    xquat = jnp.concatenate([wquat[None], quat])
    gb = np.asarray(mx.geom_bodyid)
    gpos, gmat = jax.vmap(mjx_support.local_to_global)(xpos[gb], xquat[gb], m.geom_pos,
                                                       m.geom_quat)
    return gpos, gmat.reshape(-1, 3, 3), xpos


def kinematics(mx: mjx.Model, fields: dict, qpos: jax.Array):
    """Forward kinematics of one episode: (geom_xpos (G, 3), geom_xmat (G, 3, 3), xpos).

    Our templates are flat (every body a child of the world with one free, slide or hinge
    joint), so this is `mjx.kinematics`' arithmetic with the same `mjx` math functions, for
    every body at once and only for what the renderer and the env read (body and geom
    poses), without the tree walk, anchors, axes, inertial frames or sites (642 jaxpr
    equations for `roomr` instead of 1,480; bit-equal there on the CPU). Any other template
    takes `mjx.kinematics` (`mjx_kinematics`); tests compare the two and MuJoCo's C
    `mj_kinematics`.
    """
    lay = _joint_layout(mx)
    if lay is None:
        return mjx_kinematics(mx, fields, qpos)
    with jax.default_matmul_precision("highest"):  # mjx math's dots: f32, not a GPU's TF32
        return _flat_kinematics(mx, fields, qpos, lay)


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
