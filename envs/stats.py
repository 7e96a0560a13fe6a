"""Task-distribution statistics of a generated dataset (the same keys as the RoomR reference)."""

from __future__ import annotations

import numpy as np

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


def dataset_stats(arrays: dict, family: str) -> dict:
    """Statistics of a loaded dataset (`envs.dataset.load`)."""
    _, lay = tp.template_model(family)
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
    return summary_of(total, moved.sum(1), deltas, disp, dz, np.array(twin, bool),
                    valid.sum(1), arrays["start_energy"], arrays["area"][s])
