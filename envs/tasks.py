"""Rearrangement tasks per RoomR's generator: the shuffle of a settled goal scene.

Change slot `i` of a scene (its episode index; for `mrmir`, 17 x the apartment index mod 50;
see `change_slot`) moves `1 + floor(5 i / 50)` objects when no openable is changed; for odd
`i` in a scene with openables it changes one openness (by more than 0.2) and moves
`floor(5 i / 50)` objects, so total changes are uniform on 1..5 over a scene's 50 slots.
A moved object goes to another free place on a support surface (for `mrmir` possibly in
another room). A task is redrawn (`REJECTIONS` names why, and `Task.rejected` counts the
draws each reason turned down) when a move finds no free place, when physics does not settle,
when the start and goal states share no reachable cell, when some change cannot be undone
under the env's own rules from a reachable pose (`envs.feasible`: PICKUP of a moved object
in the start state, its snap DROP in the goal configuration, OPEN_CLOSE of a changed
openable), or when its start energy is 0.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import mujoco
import numpy as np

from envs import levels as lv
from envs import metrics as mt
from envs import navigation as nav
from envs import template as tp
from envs import truth
from envs.placement import try_place, yaw_half_extents
from envs.scene import Scene
from envs.settle import Settler
from envs.feasible import Feasibility

MIN_OPEN_DELTA = 0.25  # RoomR never changes openness by less than 0.2; keep clear of it
AREA_BINS = (10.0, 60.0, 150.0, 300.0)
EXPLORE_BUDGET = (50, 200, 300, 500, 800)
NAV_BUDGET = (50, 80, 100, 200, 300)
# why a draw is turned down, in the order the generator checks
REJECTIONS = ("no_place", "settle", "no_shared_cell", "pickup", "snap", "open_close",
              "zero_energy")


def budgets(family: str, area: float) -> tuple[int, int]:
    """(exploration steps, per-object navigation steps) for a scene of a (task or template)
    family."""
    if lv.task_family(family) == "roomr":
        return 300, 50
    k = int(np.searchsorted(AREA_BINS, area, side="right"))
    return EXPLORE_BUDGET[k], NAV_BUDGET[k]


def change_slot(family: str, scene_index: int, episode_index: int) -> int:
    """Which of RoomR's 50 per-scene change counts an episode takes.

    RoomR cycles the counts over a scene's 50 episodes; `mrmir` has one episode per apartment,
    so the cycle runs over apartments instead (else every apartment would get one move),
    stepped by 17 (coprime to 50) so that any few consecutive apartments already mix counts.
    """
    return episode_index if family == "roomr" else (17 * scene_index) % 50


def num_changes(i: int, has_openables: bool) -> tuple[int, int]:
    """(moves, openness changes) of change slot `i` (see `change_slot`)."""
    base = (5 * i) // 50
    if i % 2 == 1 and has_openables:
        return base, 1
    return 1 + base, 0


@dataclasses.dataclass
class Task:
    goal_qpos: np.ndarray
    start_qpos: np.ndarray
    agent_start: np.ndarray  # (3,) int: lattice i, j (x = 0.25 i, y = 0.25 j) and heading 0..3
    moved: np.ndarray  # (N,) bool
    open_changed: np.ndarray  # (O,) bool
    start_energy: float
    explore_budget: int
    nav_budget: int
    redraws: int
    open_toggle: np.ndarray = None  # (O,) openness OPEN_CLOSE toggles to (`toggle_openness`)
    rejected: dict = dataclasses.field(default_factory=dict)  # REJECTIONS -> draws turned down
    mjx: bool = False  # settled by batched mjx.step (generator option)


def truth_openness(lay, fields, qpos) -> np.ndarray:
    """(O,) openness in [0, 1] of every openable slot (0 for unused ones)."""
    qmax = np.asarray(fields["open_qmax"], float)
    q = np.asarray(qpos, float)[lay.openable_qpos]
    return np.where(np.asarray(fields["open_valid"], bool), q / np.where(qmax == 0, 1, qmax), 0.0)


def toggle_openness(rng, goal, start, valid) -> np.ndarray:
    """(O,) float32 the second openness of RoomR 2023's open/close toggle (`tasks.py`,
    `UnshuffleTask`): a changed openable's goal openness; for an unchanged one a uniform draw
    from [0, o - d] and [o + d, 1] (o its openness, d = `MIN_OPEN_DELTA`, RoomR's 0.2 with a
    margin), each part in proportion to its length."""
    out = np.zeros(len(goal), np.float32)
    for k in np.flatnonzero(np.asarray(valid, bool)):
        o = float(start[k])
        if abs(goal[k] - o) > 1e-6:
            out[k] = goal[k]
            continue
        lo, hi = max(o - MIN_OPEN_DELTA, 0.0), max(1.0 - (o + MIN_OPEN_DELTA), 0.0)
        u = rng.uniform(0.0, lo + hi)
        out[k] = u if u < lo else o + MIN_OPEN_DELTA + (u - lo)
    return out


@functools.lru_cache(maxsize=None)
def _energies_fn(family: str):
    _, lay = tp.template_model(family)

    def fn(fields, goal_q, cur_q):
        g = truth.metric_state(lay, fields, goal_q)
        c = truth.metric_state(lay, fields, cur_q)
        return mt.room_energies(g, c)

    return jax.jit(fn)


def energies(family: str, fields: dict, goal_q: np.ndarray, cur_q: np.ndarray) -> np.ndarray:
    """Per tracked object RoomR energies (objects then openables)."""
    f = {k: np.asarray(fields[k], np.float32 if fields[k].dtype.kind == "f" else None)
         for k in ("obj_half", "obj_valid", "open_valid", "open_qmax")}
    return np.asarray(_energies_fn(family)(f, goal_q.astype(np.float32),
                                           cur_q.astype(np.float32)))


class SceneTasks:
    """Draws tasks for one scene: settles its goal state once, then shuffles it."""

    def __init__(self, scene: Scene, fields: dict):
        self.scene, self.fields = scene, fields
        self.family = scene.family
        _, self.layout = tp.template_model(self.family)
        self.settler = Settler(self.family, fields, scene.plan.rects)
        res = self.settler.settle(fields["qpos"])
        self.goal_valid, self.goal_reason = res.valid, res.reason
        self.goal_qpos = res.qpos
        self.obj_surface = np.array(scene.obj_surface)
        self.feasible = Feasibility(self.family, fields)

    # --- geometry of a configuration -------------------------------------------------------
    def _obstacles(self, data: mujoco.MjData) -> np.ndarray:
        """Footprints of every visible geom that reaches into the agent's height band."""
        m, lay = self.settler.model, self.layout
        gs = np.concatenate([lay.boxes, lay.openable_geoms, lay.obj_parts.ravel()])
        gs = gs[m.geom_rgba[gs, 3] > 0]
        xmat = data.geom_xmat[gs].reshape(-1, 3, 3)
        half = np.einsum("gij,gj->gi", np.abs(xmat), tp.geom_aabb(m.geom_type[gs],
                                                                 m.geom_size[gs])[:, 3:])
        lo, hi = data.geom_xpos[gs] - half, data.geom_xpos[gs] + half
        band = (hi[:, 2] > 0.03) & (lo[:, 2] < 1.8)
        return np.concatenate([lo[band, :2], hi[band, :2]], 1)

    def reachable(self, qpos: np.ndarray):
        """(xs, ys, reachable) lattice of a configuration (largest free component)."""
        d = self.settler.data
        d.qpos[:] = qpos
        mujoco.mj_forward(self.settler.model, d)
        xs, ys, free = nav.free_lattice(self.scene.plan, self._obstacles(d))
        return xs, ys, nav.largest_component(free)

    def undo_fails(self, start_q, moved, open_changed, cells) -> str:
        """"" when every change can be undone from one of `cells` (reachable in both states)
        under the env's rules, else the first failing rule's `REJECTIONS` name."""
        lay, f = self.layout, self.feasible
        for i in np.flatnonzero(moved):
            a = lay.obj_qpos[i]
            if not f.can_pick_up(start_q, cells, int(i), start_q[a:a + 3]):
                return "pickup"
            if not f.can_snap(self.goal_qpos, cells, int(i), self.goal_qpos[a:a + 3]):
                return "snap"
        if open_changed.any():
            d = self.settler.data
            d.qpos[:] = start_q
            mujoco.mj_kinematics(self.settler.model, d)
            for k in np.flatnonzero(open_changed):
                centre = d.geom_xpos[lay.openable_geoms[k]]
                if not f.can_open_close(start_q, cells, int(k), centre):
                    return "open_close"
        return ""

    # --- the shuffle ------------------------------------------------------------------------
    def _object_aabbs(self, qpos, skip):
        lay = self.layout
        boxes = [np.concatenate([c - h, c + h]) for c, h in self.scene.boxes]
        for inst, p, yaw in zip(self.scene.clutter, self.scene.clutter_pos,
                                self.scene.clutter_yaw):  # the hard level's clutter
            he = yaw_half_extents(inst.half_extents, yaw)
            boxes.append(np.concatenate([p - he, p + he]))
        for i in np.flatnonzero(self.fields["obj_valid"]):
            if i in skip:
                continue
            a = lay.obj_qpos[i]
            q = qpos[a + 3:a + 7]
            yaw = 2 * np.arctan2(q[3], q[0])
            he = yaw_half_extents(self.fields["obj_half"][i], yaw)
            boxes.append(np.concatenate([qpos[a:a + 3] - he, qpos[a:a + 3] + he]))
        return boxes

    def _move(self, rng, qpos, i):
        """Places object `i` somewhere new; returns (qpos, ok)."""
        inst = self.scene.objects[i]
        surfaces = self.scene.surfaces
        k0 = self.obj_surface[i]
        z0 = surfaces[k0].z
        area = np.array([max(s.area, 1e-3)
                         for s in surfaces])
        dz = np.array([abs(s.z - z0) for s in surfaces])
        centres = np.array([(s.rect[:2] + s.rect[2:]) / 2 for s in surfaces])
        far = np.linalg.norm(centres - surfaces[k0].rect[:2] / 2 - surfaces[k0].rect[2:] / 2, axis=1)
        w = np.sqrt(area) * np.exp(-dz / 0.22) * np.exp(-far / 3.0)
        w[k0] = 0.0
        fits = np.array([2 * inst.half_extents[2] <= s.clearance for s in surfaces])
        w = np.where(fits, w, 0.0)
        # RoomR moves about a sixth of its objects by under 0.5 m: a local move on the same
        # surface; otherwise another surface, preferring ones of similar height.
        local = rng.uniform() < 0.3 or w.sum() == 0
        w = w / max(w.sum(), 1e-12)
        aabbs = self._object_aabbs(qpos, skip={i})
        a = self.layout.obj_qpos[i]
        for _ in range(20):
            k = k0 if local else int(rng.choice(len(surfaces), p=w))
            p, yaw = try_place(rng, inst, surfaces[k], aabbs,
                               near=qpos[a:a + 2] if local else None)
            if p is None or np.linalg.norm(p[:2] - qpos[a:a + 2]) < 0.2:
                continue
            q = qpos.copy()
            q[a:a + 3] = p
            q[a + 3:a + 7] = tp.yaw_quat(yaw)
            return q, True
        return qpos, False

    def draw(self, rng: np.random.Generator, i: int, max_redraws: int = 30) -> Task | None:
        """Task of change slot `i` (see `change_slot`), or None when none is valid in
        `max_redraws`."""
        f, lay = self.fields, self.layout
        valid_obj = np.flatnonzero(f["obj_valid"])
        valid_open = np.flatnonzero(f["open_valid"])
        n_move, n_open = num_changes(i, len(valid_open) > 0)
        n_move = min(n_move, len(valid_obj))
        goal_reach = self.reachable(self.goal_qpos)
        rejected = dict.fromkeys(REJECTIONS, 0)
        for attempt in range(max_redraws):
            q = self.goal_qpos.copy()
            moved = np.zeros(lay.cap.objects, bool)
            open_changed = np.zeros(lay.num_openables, bool)
            ok = True
            for obj in rng.choice(valid_obj, n_move, replace=False):
                q, placed = self._move(rng, q, int(obj))
                ok &= placed
                moved[obj] = True
            if n_open:
                k = int(rng.choice(valid_open))
                cur = self.goal_qpos[lay.openable_qpos[k]] / f["open_qmax"][k]
                delta = rng.uniform(MIN_OPEN_DELTA, 0.65)
                up_ok, down_ok = cur + delta <= 1.0, cur - delta >= 0.0
                up = up_ok if up_ok != down_ok else rng.uniform() < 0.5
                new = float(np.clip(cur + delta if up else cur - delta, 0.0, 1.0))
                if abs(new - cur) < MIN_OPEN_DELTA:
                    new = 1.0 if cur < 0.5 else 0.0
                q[lay.openable_qpos[k]] = new * f["open_qmax"][k]
                open_changed[k] = True
            if not ok:
                rejected["no_place"] += 1
                continue
            res = self.settler.settle(q)
            if not res.valid:
                rejected["settle"] += 1
                continue
            start_q = res.qpos
            xs, ys, start_reach = self.reachable(start_q)
            both = start_reach & goal_reach[2]
            if both.sum() == 0:
                rejected["no_shared_cell"] += 1
                continue
            reason = self.undo_fails(start_q, moved, open_changed,
                                     np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)[both])
            if reason:
                rejected[reason] += 1
                continue
            e = energies(self.family, f, self.goal_qpos, start_q)
            if e.sum() <= 0:
                rejected["zero_energy"] += 1
                continue
            idx = np.argwhere(both)
            ci, cj = idx[rng.integers(len(idx))]
            i0 = int(np.round(xs[0] / nav.LATTICE))
            j0 = int(np.round(ys[0] / nav.LATTICE))
            start = np.array([ci + i0, cj + j0, rng.integers(4)], np.int32)
            eb, nb = budgets(self.family, self.scene.plan.area)
            toggle = toggle_openness(rng, truth_openness(lay, f, self.goal_qpos),
                                     truth_openness(lay, f, start_q), f["open_valid"])
            return Task(self.goal_qpos, start_q, start, moved, open_changed, float(e.sum()), eb,
                        nb, attempt, toggle, rejected)
        return None
