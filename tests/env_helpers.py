"""Helpers of the step-function tests (test_env, test_rules): one task, energies, a view."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs import env as E
from envs import metrics as mt
from envs import template as tp
from envs import truth
from envs.camera import CameraConfig

CFG = E.EnvConfig(family="roomr", camera=CameraConfig(resolution=24))
LAYOUT = tp.template_model("roomr")[1]


@functools.lru_cache(maxsize=None)
def functions():
    """(reset, step, observe) of `CFG`, jitted once per process (test_env and test_rules)."""
    reset = jax.jit(functools.partial(E.reset, CFG))
    step = jax.jit(functools.partial(E.step, CFG))
    observe = jax.jit(lambda s: E.observed(CFG, s))
    return reset, step, observe


def task(arrays, row):
    return jax.tree_util.tree_map(lambda x: x[0], E.tasks_from_dataset(arrays, [row]))


def energy(state):
    g = truth.metric_state(LAYOUT, state.task.fields, state.task.goal_qpos)
    return np.asarray(mt.room_energies(g, E.final_metric_states(CFG, state)))


def slot_map(kind: str) -> np.ndarray:
    """(ngeom,) object slot ("obj") or openable slot ("open") of each geom, -1 otherwise."""
    out = np.full(tp.template_model("roomr")[0].ngeom, -1)
    if kind == "obj":
        for k, parts in enumerate(LAYOUT.obj_parts):
            out[parts] = k
    else:
        out[LAYOUT.openable_geoms] = np.arange(LAYOUT.num_openables)
    return out


def view_of(state, observe, target, slots_of_gid, want, radii=(0.5, 0.75, 1.0, 1.25)):
    """A pose near `target` from which slot `want` is visible (brute force, test only)."""
    for r in radii:
        for ang in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            xy = np.round((target[:2] + r * np.array([np.cos(ang), np.sin(ang)])) / 0.25) * 0.25
            if E._blocked(CFG, state, jnp.asarray(xy, jnp.float32)):
                continue
            for h in range(4):
                for p in (0, -1, -2):
                    s = observe(state.replace(xy=jnp.asarray(xy, jnp.float32), heading=jnp.int32(h),
                                              pitch=jnp.int32(p)))
                    gid = np.asarray(s.sim.geom_id)
                    if np.any(slots_of_gid[np.maximum(gid, 0)][gid >= 0] == want):
                        return s
    raise AssertionError("no view found")
