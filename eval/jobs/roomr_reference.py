"""Statistics of the real RoomR episodes (`shared/roomr/*.json.gz`), same keys as ours."""

from __future__ import annotations

import gzip
import json

import numpy as np

from envs.stats import summary_of

# Known defect of the 2023 train file: goal poses hundreds of metres below the floor.
SKIP = {("FloorPlan205", 12), ("FloorPlan205", 23), ("FloorPlan205", 32), ("FloorPlan205", 33),
        ("FloorPlan205", 34)}
MOVED_EPS = 1e-3  # m


def _p(d):
    return np.array([d["x"], d["y"], d["z"]], float)


def roomr_stats(path: str, max_episodes: int | None = None) -> dict:
    """Statistics of a RoomR episode file (y is up in AI2-THOR)."""
    with gzip.open(path, "rt") as fh:
        data = json.load(fh)
    total, moved_n, deltas, disp, dz, twin, picks, energy = [], [], [], [], [], [], [], []
    count = 0
    for scene in sorted(data):
        for i, ep in enumerate(data[scene]):
            if (scene, i) in SKIP:
                continue
            start = {o["name"]: _p(o["position"]) for o in ep["starting_poses"]}
            goal = {o["name"]: _p(o["position"]) for o in ep["target_poses"]}
            types = [n.split("_")[0] for n in goal]
            moved = [n for n in goal if np.linalg.norm(start[n] - goal[n]) > MOVED_EPS]
            for n in moved:
                disp.append(float(np.linalg.norm(start[n] - goal[n])))
                dz.append(float(start[n][1] - goal[n][1]))
                twin.append(types.count(n.split("_")[0]) > 1)
            for o in ep.get("openable_data", []):
                deltas.append(abs(o["start_openness"] - o["target_openness"]))
            moved_n.append(len(moved))
            total.append(len(moved) + len(ep.get("openable_data", [])))
            picks.append(len(goal))
            energy.append(ep["pose_diff_energy"])
            count += 1
            if max_episodes and count >= max_episodes:
                break
        if max_episodes and count >= max_episodes:
            break
    return summary_of(total, moved_n, deltas, disp, dz, np.array(twin), picks, energy, None)
