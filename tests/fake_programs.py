"""A cheap program of the episode program's signature, for tests of the run machinery
(batches, resuming, sharding, hosts): the RoomR metrics of the shuffled start state (what the
`null` agent scores, without running its episode), every other result key 0."""

import jax
import jax.numpy as jnp

from envs import metrics as mt
from envs import truth
from eval import results as R


def start_state_program(cfg):
    lay = cfg.layout()

    def one(task):
        g = truth.metric_state(lay, task.fields, task.goal_qpos)
        s = truth.metric_state(lay, task.fields, task.start_qpos)
        m = mt.compute_metrics(g, s, s)
        out = {k: jnp.float32(0) for k in R.PROGRAM_KEYS}
        out.update({k: m[k] for k in ("success", "fixed_strict", "misplaced",
                                      "energy_remaining")},
                   start_energy=m["start_energy_total"], end_energy=m["end_energy_total"])
        return out

    return jax.jit(lambda params, tasks, enc, keys: jax.vmap(one)(tasks))
