"""Physical settling of placed objects, and the checks that make a configuration invalid.

The generator settles every configuration with MuJoCo's own `mj_step` on the host (one C model
per scene, compiled from the same template layout; 1.5 s of simulated time with drawers and
doors held at their openness). This is deterministic and about 50 ms a scene on one core,
where MJX's `mjx.step` on a CPU measured about 0.2 s per room-step for this template, which
made generating thousands of episodes impractical in CI; see the README. A configuration is
invalid (and the task redrawn) when any object ends with a non-finite state, below the floor,
outside the rooms, or still moving.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs import template as tp

SETTLE_SECONDS = 1.5
MAX_FINAL_SPEED = 0.05  # m/s
FLOOR_TOLERANCE = 0.02  # m below z = 0 that still counts as on the floor


@dataclasses.dataclass
class SettleResult:
    qpos: np.ndarray
    valid: bool
    reason: str  # "" when valid


class Settler:
    """Settles configurations of one scene (one compiled C model, reused)."""

    def __init__(self, family: str, fields: dict, plan_rects: np.ndarray):
        self.family = family
        self.model = mujoco.MjModel.from_xml_string(tp.template_xml(family, fields))
        self.data = mujoco.MjData(self.model)
        _, self.layout = tp.template_model(family)
        self.valid_obj = np.asarray(fields["obj_valid"], bool)
        self.rects = plan_rects

    def settle(self, qpos: np.ndarray) -> SettleResult:
        m, d, lay = self.model, self.data, self.layout
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos
        held_q = lay.openable_qpos
        held_v = np.array([_dof_of_qpos(m, a) for a in held_q], int)
        parked = np.flatnonzero(~self.valid_obj)
        park_q = np.concatenate([lay.obj_qpos[i] + np.arange(7) for i in parked]).astype(int) \
            if len(parked) else np.zeros(0, int)
        park_v = np.concatenate([_dof_of_qpos(m, lay.obj_qpos[i]) + np.arange(6)
                                 for i in parked]).astype(int) if len(parked) else np.zeros(0, int)
        fixed_q = np.concatenate([held_q, park_q]).astype(int)
        fixed_v = np.concatenate([held_v, park_v]).astype(int)
        q_fixed = qpos[fixed_q].copy()
        for _ in range(int(round(SETTLE_SECONDS / m.opt.timestep))):
            mujoco.mj_step(m, d)
            d.qpos[fixed_q] = q_fixed
            d.qvel[fixed_v] = 0.0
        q = d.qpos.copy()
        return SettleResult(q, *self.check(q, d.qvel.copy()))

    def check(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[bool, str]:
        lay = self.layout
        if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))):
            return False, "non-finite state"
        for i in np.flatnonzero(self.valid_obj):
            a = lay.obj_qpos[i]
            p = qpos[a:a + 3]
            if p[2] < -FLOOR_TOLERANCE:
                return False, f"object {i} below the floor"
            r = self.rects
            inside = (p[0] >= r[:, 0]) & (p[0] <= r[:, 2]) & (p[1] >= r[:, 1]) & (p[1] <= r[:, 3])
            if not inside.any():
                return False, f"object {i} outside the rooms"
            v = _dof_of_qpos(self.model, a)
            if np.linalg.norm(qvel[v:v + 3]) > MAX_FINAL_SPEED:
                return False, f"object {i} still moving"
        return True, ""


def _dof_of_qpos(m: mujoco.MjModel, qadr: int) -> int:
    """The first dof address of the joint whose qpos starts at `qadr`."""
    j = int(np.flatnonzero(m.jnt_qposadr == qadr)[0])
    return int(m.jnt_dofadr[j])
