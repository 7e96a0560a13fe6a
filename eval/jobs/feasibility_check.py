"""Can every changed object of a generated task be seen from a reachable pose, within reach?

An independent check of the task generator (`envs.tasks`), for RoomR's 2023 rule that a
changed object must be interactable from a reachable agent pose. It shares no code with the
generator's own check (`envs.feasible`, the env's interaction rules) nor with the env:
each episode's scene is built with plain MuJoCo from the dataset (`envs.template.template_xml`
with the episode's fields), and for every changed object -- a moved object at its start pose
in the start state and at its goal pose in the goal state, a changed openable in the start
state -- MuJoCo's C `mj_ray` is cast from the camera (x, y, 1.5 m) of every reachable 0.25 m
lattice cell within 1.5 m (horizontally, AI2-THOR's `visibilityDistance` from the agent's
vertical axis) of the object's centre towards a few points of the object: its centre, the
centre of its top face and its 8 corners, the last nine shrunk 20% towards the centre. The
object is visible from a cell when some ray's first hit is one of its own (visible) geoms; an
object no reachable cell sees is *infeasible*.

Invisible geoms (alpha 0: parked slots, unused part slots, the objects' collision boxes) are
never hit: the scene has no geom materials, so `mj_ray` skips them itself, and `scene_model`
makes sure of both conditions. The reachable cells are the dataset's stored mask (`reachable`,
cell (i, j) at x = 0.25 i, y = 0.25 j), which the generator computes in the goal state; the
same cells serve the start state.

`cavr check-feasibility --dataset roomr --split test --episodes 1000 --stride 1 [--data DIR]
[--seed 0] [--json out.json] [--workers N]` (or `python -m eval.jobs.feasibility_check`)
checks the first 1000 rows; with a stride above 1 it checks rows 0, stride, ... and asks for
the whole split, so that its cache entry is shared with other commands.
"""

from __future__ import annotations

import dataclasses
import sys

import mujoco
import numpy as np
from tqdm import tqdm

from envs import dataset as ds
from envs import template as tp
from eval.cli.args import Parser, UsageError, add_feasibility_args
from eval.jobs.files import write_json_atomic

LATTICE = 0.25  # m, cell (i, j) of the reachable mask is at (0.25 i, 0.25 j)
CAMERA_HEIGHT = 1.5  # m
VISIBILITY_DISTANCE = 1.5  # m, horizontal, from the agent's vertical axis to the object centre
SHRINK = 0.8  # target points other than the centre are pulled 20% towards it

# local (x, y, z) signs of the target points: the centre, the top face's centre, 8 corners
_SIGNS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
                  + [[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)
                     for sz in (-1.0, 1.0)])


@dataclasses.dataclass(frozen=True)
class Target:
    """One changed object in one state: where to aim, and which geoms count as a hit."""

    slot: str  # "obj3", "slide1", "hinge0"
    which: str  # "start" or "goal"
    centre: np.ndarray  # (3,)
    points: np.ndarray  # (P, 3)
    geoms: frozenset


def scene_model(family: str, fields: dict) -> mujoco.MjModel:
    """The episode's scene, compiled by MuJoCo from the template filled with `fields`.

    Every geom of the template's parked slots, an object's unused part slots and its
    collision box has alpha 0; `mj_ray` skips geoms of alpha 0 that have no material, so
    this makes sure no geom has a material and that the collision boxes are transparent.
    """
    _, lay = tp.template_model(family)
    m = mujoco.MjModel.from_xml_string(tp.template_xml(family, fields))
    if m.ngeom != lay.ngeom or m.nbody != lay.nbody or m.nq != lay.nq:
        raise RuntimeError("the scene's MJCF does not keep the template's geom and body order")
    if (m.geom_matid >= 0).any():
        raise RuntimeError("a scene geom has a material: mj_ray would not skip it at alpha 0")
    m.geom_rgba[lay.obj_collision, 3] = 0.0
    return m


def box_points(centre: np.ndarray, rot: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(10, 3) target points of an oriented box: centre, top-face centre, 8 corners, the last
    nine shrunk towards the centre by `SHRINK`."""
    local = _SIGNS * half * np.where(np.any(_SIGNS != 0, 1, keepdims=True), SHRINK, 1.0)
    return centre + local @ rot.T


def targets(family: str, fields: dict, model: mujoco.MjModel, data: mujoco.MjData,
            qpos: np.ndarray, which: str) -> list[Target]:
    """The changed objects of an episode in one state ("start": moved objects and changed
    openables at `qpos`; "goal": moved objects only)."""
    _, lay = tp.template_model(family)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    shown = model.geom_rgba[:, 3] > 0
    out = []
    for i in np.flatnonzero(np.asarray(fields["moved"], bool)):
        b = lay.obj_bodies[i]
        c, rot = data.xpos[b].copy(), data.xmat[b].reshape(3, 3).copy()
        geoms = frozenset(int(g) for g in lay.obj_parts[i] if shown[g])
        out.append(Target(f"obj{i}", which, c,
                          box_points(c, rot, np.asarray(fields["obj_half"][i], float)), geoms))
    if which == "start":
        names = [f"slide{k}" for k in range(lay.cap.slides)]
        names += [f"hinge{k}" for k in range(lay.cap.hinges)]
        for k in np.flatnonzero(np.asarray(fields["open_changed"], bool)):
            g = int(lay.openable_geoms[k])
            c, rot = data.geom_xpos[g].copy(), data.geom_xmat[g].reshape(3, 3).copy()
            out.append(Target(names[k], which, c, box_points(c, rot, model.geom_size[g]),
                              frozenset([g] if shown[g] else [])))
    return out


def reachable_cells(reachable: np.ndarray) -> np.ndarray:
    """(K, 2) x, y of the reachable lattice cells of a stored mask."""
    return np.argwhere(np.asarray(reachable, bool)).astype(float) * LATTICE


def seen(model: mujoco.MjModel, data: mujoco.MjData, target: Target,
         cells: np.ndarray) -> bool:
    """True when a ray from some cell's camera within reach first hits one of the target's
    geoms (the scene's kinematics must be done for the target's state)."""
    if not target.geoms or len(cells) == 0:
        return False
    d = np.linalg.norm(cells - target.centre[:2], axis=1)
    near = np.flatnonzero(d <= VISIBILITY_DISTANCE + 1e-9)
    geomid = np.full(1, -1, np.int32)
    for k in near[np.argsort(d[near], kind="stable")]:  # nearest first: an early success
        cam = np.array([cells[k, 0], cells[k, 1], CAMERA_HEIGHT])
        for p in target.points:
            v = p - cam
            n = np.linalg.norm(v)
            if n < 1e-9:
                continue
            mujoco.mj_ray(model, data, cam, v / n, None, 1, -1, geomid)
            if int(geomid[0]) in target.geoms:
                return True
    return False


def check_episode(family: str, fields: dict, model: mujoco.MjModel | None = None) -> list[dict]:
    """One record per changed object and state of an episode (`envs.dataset.episode_fields`):
    {"slot", "which", "feasible", "cells"} (cells: reachable cells within reach)."""
    model = scene_model(family, fields) if model is None else model
    data = mujoco.MjData(model)
    cells = reachable_cells(fields["reachable"])
    out = []
    for which, q in (("start", fields["start_qpos"]), ("goal", fields["goal_qpos"])):
        ts = targets(family, fields, model, data, np.asarray(q, float), which)
        data.qpos[:] = np.asarray(q, float)
        mujoco.mj_kinematics(model, data)
        for t in ts:
            near = int((np.linalg.norm(cells - t.centre[:2], axis=1)
                        <= VISIBILITY_DISTANCE + 1e-9).sum()) if len(cells) else 0
            out.append({"slot": t.slot, "which": which, "feasible": seen(model, data, t, cells),
                        "cells": near})
    return out


def _check_rows(job) -> list[tuple[int, int, int, list[dict]]]:
    """(episode id, moved, changed openables, records) of each row of `job` = (family,
    arrays, rows); one scene model per scene, reused by its episodes."""
    family, arrays, rows = job
    models, out = {}, []
    for r in rows:
        f = ds.episode_fields(arrays, int(r))
        s = int(arrays["scene_index"][r])
        if s not in models:  # the scene's fields are shared by its episodes
            models = {s: scene_model(family, f)}
        out.append((int(f["episode_id"]), int(np.asarray(f["moved"], bool).sum()),
                    int(np.asarray(f["open_changed"], bool).sum()),
                    check_episode(family, f, models[s])))
    return out


def check(arrays: dict, family: str, rows, progress: bool = True, workers: int = 1) -> dict:
    """The feasibility record of the given dataset rows (`workers` processes, each a run of
    consecutive rows)."""
    rows = list(rows)
    size = max(1, min(25, -(-len(rows) // max(workers, 1))))
    chunks = [rows[k:k + size] for k in range(0, len(rows), size)]
    jobs = [(family, arrays, c) for c in chunks]
    results = (ds.map_cpu_workers(_check_rows, jobs, workers) if workers > 1 and len(jobs) > 1
               else map(_check_rows, jobs))
    moved = openables = 0
    bad = {"moved_start": 0, "moved_goal": 0, "openable_start": 0}
    infeasible, eps_any, eps_moved = [], 0, 0
    with tqdm(total=len(rows), desc=f"feasibility {family}", unit="ep",
              disable=not progress) as bar:
        for part in results:
            for episode_id, n_moved, n_open, recs in part:
                moved += n_moved
                openables += n_open
                any_bad = any_moved = False
                for rec in recs:
                    if rec["feasible"]:
                        continue
                    kind = "moved" if rec["slot"].startswith("obj") else "openable"
                    bad[f"{kind}_{rec['which']}"] += 1
                    any_bad = True
                    any_moved |= kind == "moved"
                    infeasible.append({"episode_id": episode_id, "slot": rec["slot"],
                                       "which": rec["which"], "cells_in_reach": rec["cells"]})
                eps_any += any_bad
                eps_moved += any_moved
            bar.update(len(part))

    def frac(a, b):
        return a / b if b else None

    return {
        "episodes_checked": len(rows),
        "changed_objects": {"moved": moved, "openables": openables},
        "infeasible_at_start": {"moved": bad["moved_start"], "openables": bad["openable_start"],
                                "total": bad["moved_start"] + bad["openable_start"]},
        "infeasible_at_goal": {"moved": bad["moved_goal"]},
        "fraction_infeasible": {"moved_at_start": frac(bad["moved_start"], moved),
                                "moved_at_goal": frac(bad["moved_goal"], moved),
                                "openables_at_start": frac(bad["openable_start"], openables)},
        "episodes_with_infeasible": eps_any,
        "episodes_with_infeasible_moved": eps_moved,
        "infeasible": infeasible,
    }


def parser() -> Parser:
    p = Parser(prog="python -m eval.jobs.feasibility_check", description=__doc__.split("\n")[0])
    add_feasibility_args(p)
    return p


def run(a) -> dict:
    from eval.jobs.datasets import get_dataset

    total = ds.check_request(a.dataset, a.split, None)
    need = None if a.episodes is None else (a.episodes - 1) * a.stride + 1
    if need is not None and need > total:
        raise UsageError(f"--episodes {a.episodes} with --stride {a.stride} needs {need} "
                         f"episodes, but {a.dataset}/{a.split} has {total}.")
    arrays, manifest = get_dataset(a.dataset, a.split, a.episodes if a.stride == 1 else None,
                                   a.seed, a.data, a.level)
    family = ds.template_family_of(manifest)
    have = len(arrays["episode_id"])
    if need is None:  # every stride-th row of what there is
        need = (-(-have // a.stride) - 1) * a.stride + 1
    if need > have:
        raise UsageError(f"--episodes {a.episodes} with --stride {a.stride} needs {need} "
                         f"episodes, but the dataset has {have}.")
    rows = list(range(0, need, a.stride))
    rec = {"dataset": manifest["family"], "level": manifest["level"],
           "split": manifest.get("split", a.split),
           "seed": manifest.get("seed", a.seed), "stride": a.stride,
           "rows": [rows[0], rows[-1]],
           "method": {"camera_height_m": CAMERA_HEIGHT, "lattice_m": LATTICE,
                      "visibility_distance_m": VISIBILITY_DISTANCE,
                      "points": "centre, top-face centre, 8 corners (shrunk 20%)",
                      "reachable": "the dataset's stored mask (goal state), for both states"}}
    rec.update(check(arrays, family, rows, progress=not a.quiet, workers=a.workers))
    return rec


def summary(rec: dict) -> str:
    c, s, g = rec["changed_objects"], rec["infeasible_at_start"], rec["infeasible_at_goal"]

    def pct(a, b):
        return f"{100 * a / b:.1f}%" if b else "n/a"

    return (f"{rec['dataset']}/{rec['split']}: {rec['episodes_checked']} episodes (stride "
            f"{rec['stride']}), {c['moved']} moved objects, {c['openables']} changed openables\n"
            f"  infeasible at start pose: {s['moved']} moved ({pct(s['moved'], c['moved'])}), "
            f"{s['openables']} openables ({pct(s['openables'], c['openables'])})\n"
            f"  infeasible at goal pose:  {g['moved']} moved ({pct(g['moved'], c['moved'])})\n"
            f"  episodes with an infeasible object: {rec['episodes_with_infeasible']} "
            f"(with an infeasible moved object: {rec['episodes_with_infeasible_moved']})")


def command(a) -> int:
    """`cavr check-feasibility`: checks, prints the summary, writes --json."""
    rec = run(a)
    if a.json:
        write_json_atomic(a.json, rec)
    print(summary(rec))
    for x in rec["infeasible"]:
        print(f"  episode {x['episode_id']} {x['slot']} ({x['which']}, "
              f"{x['cells_in_reach']} reachable cells within reach)")
    return 0


def main(argv=None) -> int:
    prog = "python -m eval.jobs.feasibility_check"
    try:
        return command(parser().parse_args(argv))
    except (UsageError, ds.DatasetError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"{prog}: {err.strerror or err}: '{err.filename}'.", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
