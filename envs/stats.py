"""Task-distribution statistics of a generated dataset (the same keys as the RoomR reference)."""

from __future__ import annotations

import numpy as np

from envs import levels as lv
from envs import template as tp


def summary_of(total_changes, moved_counts, open_deltas, disp, dz, twin, pickupables, energy,
              area):
    total_changes = np.asarray(total_changes)
    moved_counts = np.asarray(moved_counts)
    disp, dz = np.asarray(disp, float), np.asarray(dz, float)
    n = max(len(total_changes), 1)
    return {
        "episodes": int(len(total_changes)),
        "total_changes_hist": {str(k): float(np.sum(total_changes == k) / n) for k in range(1, 6)},
        "moved_hist": {str(k): float(np.sum(moved_counts == k) / n) for k in range(0, 6)},
        "frac_openness_change": float(len(open_deltas) / n),
        "openness_delta_mean": float(np.mean(open_deltas)) if len(open_deltas) else None,
        "displacement_median_m": float(np.median(disp)) if len(disp) else None,
        "displacement_p10_m": float(np.percentile(disp, 10)) if len(disp) else None,
        "displacement_p90_m": float(np.percentile(disp, 90)) if len(disp) else None,
        "frac_disp_lt_0p5": float(np.mean(disp < 0.5)) if len(disp) else None,
        "frac_disp_gt_3": float(np.mean(disp > 3.0)) if len(disp) else None,
        "frac_height_change_gt_0p3": float(np.mean(np.abs(dz) > 0.3)) if len(dz) else None,
        "frac_moved_with_same_family_twin": float(np.mean(twin)) if len(twin) else None,
        "pickupables_mean": float(np.mean(pickupables)),
        "start_energy_mean": float(np.mean(energy)),
        "area_m2_mean": None if area is None else float(np.mean(area)),
    }


def dataset_stats(arrays: dict, family: str, level: str = "standard") -> dict:
    """Statistics of a loaded dataset (`envs.dataset.load`) of task family `family` at
    `level`: RoomR's (`summary_of`) and the level's (`level_stats`)."""
    _, lay = tp.template_model(lv.template_family(family, level))
    adr = lay.obj_qpos[:, None] + np.arange(3)
    s = arrays["scene_index"]
    goal = arrays["goal_qpos"][s][:, adr]  # (E, N, 3)
    start = arrays["start_qpos"][:, adr]
    moved = arrays["moved"].astype(bool)
    fam = arrays["obj_family"][s]
    valid = arrays["obj_valid"][s].astype(bool)
    d = np.linalg.norm(start - goal, axis=-1)
    disp = d[moved]
    dz = (start - goal)[..., 2][moved]
    twin = []
    for e, i in np.argwhere(moved):
        twin.append(np.sum(valid[e] & (fam[e] == fam[e, i])) > 1)
    oq = lay.openable_qpos
    qmax = arrays["open_qmax"][s]
    safe = np.where(qmax == 0, 1.0, qmax)
    og = arrays["goal_qpos"][s][:, oq] / safe
    os_ = arrays["start_qpos"][:, oq] / safe
    ch = arrays["open_changed"].astype(bool)
    deltas = np.abs(os_ - og)[ch]
    total = moved.sum(1) + ch.sum(1)
    out = summary_of(total, moved.sum(1), deltas, disp, dz, np.array(twin, bool),
                     valid.sum(1), arrays["start_energy"], arrays["area"][s])
    return {**out, **level_stats(arrays, family, goal, start, moved)}


def level_stats(arrays: dict, family: str, goal: np.ndarray, start: np.ndarray,
                moved: np.ndarray) -> dict:
    """What makes a room hard to see (`envs.levels`), per episode's room(s):

    - `frac_moved_with_lookalike`: of the moved objects, those with another pickupable or
      clutter item of the same family and palette material in the scene (0 at the standard
      level, whose objects have no palette material);
    - `clutter_per_room_mean`, `openables_per_room_mean`: per room (an apartment's rooms
      counted from its room kinds; a standard `mrmir` apartment has none recorded: None);
    - `frac_rooms_with_change_inside_openable`: episodes with a moved object whose goal or
      start position is above a cupboard shelf (behind a door).
    """
    s = arrays["scene_index"]
    n_open = arrays["open_valid"][s].astype(bool).sum(1)
    if "room_kind" not in arrays:  # the standard level
        return {"frac_moved_with_lookalike": 0.0 if moved.any() else None,
                "clutter_per_room_mean": 0.0,
                "frac_rooms_with_change_inside_openable": 0.0,
                "openables_per_room_mean": float(np.mean(n_open)) if family == "roomr"
                else None}
    rooms = (arrays["room_kind"][s] >= 0).sum(1)
    fam, mat = arrays["obj_family"][s], arrays["obj_material"][s]
    valid = arrays["obj_valid"][s].astype(bool)
    c_ok = arrays["clutter_valid"][s].astype(bool)
    c_fam, c_mat = arrays["clutter_family"][s], arrays["clutter_material"][s]
    alike = []
    for e, i in np.argwhere(moved):
        same = valid[e] & (fam[e] == fam[e, i]) & (mat[e] == mat[e, i])
        same_c = c_ok[e] & (c_fam[e] == fam[e, i]) & (c_mat[e] == mat[e, i])
        alike.append(mat[e, i] >= 0 and (same.sum() > 1 or same_c.any()))
    box = arrays["inside_box"][s]  # (E, K, 6)
    used = arrays["inside_open"][s] >= 0

    def inside(p):  # (E, N, 3) -> (E, N) above some shelf of the scene
        lo, hi = box[:, None, :, :3], box[:, None, :, 3:]
        return (np.all((p[:, :, None] > lo) & (p[:, :, None] < hi), -1) & used[:, None]).any(-1)

    changed_inside = (moved & (inside(goal) | inside(start))).any(1)
    return {"frac_moved_with_lookalike": float(np.mean(alike)) if alike else None,
            "clutter_per_room_mean": float(np.mean(c_ok.sum(1) / rooms)),
            "frac_rooms_with_change_inside_openable": float(np.mean(changed_inside)),
            "openables_per_room_mean": float(np.mean(n_open / rooms))}
