"""Generates many episodes and counts objects lost through the floor or out of the rooms.

`python -m eval.jobs.generation_check --family roomr --episodes 10000 --workers 16 --json out.json`
draws the episodes from the train split with seeds 0, 1, ... (4000 per seed) and checks every
object of every goal and start state independently of the generator's own checks.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from envs import dataset as ds
from eval.jobs.files import write_json_atomic
from envs import template as tp


def lost_objects(arrays: dict, family: str) -> dict:
    """Counts of objects below the floor, outside every room rectangle, or non-finite."""
    _, lay = tp.template_model(family)
    adr = lay.obj_qpos[:, None] + np.arange(3)
    s = arrays["scene_index"]
    valid = arrays["obj_valid"][s].astype(bool)
    rects = arrays["room_rects"][s]  # (E, R, 4), NaN rows unused
    out = {"below_floor": 0, "outside_rooms": 0, "non_finite": 0, "objects_checked": 0}
    for name, q in (("goal", arrays["goal_qpos"][s]), ("start", arrays["start_qpos"])):
        p = q[:, adr]  # (E, N, 3)
        x, y = p[..., 0:1], p[..., 1:2]
        with np.errstate(invalid="ignore"):
            inside = ((x >= rects[:, None, :, 0]) & (x <= rects[:, None, :, 2])
                      & (y >= rects[:, None, :, 1]) & (y <= rects[:, None, :, 3])).any(-1)
        finite = np.isfinite(p).all(-1)
        out["non_finite"] += int((valid & ~finite).sum())
        out["below_floor"] += int((valid & finite & (p[..., 2] < -0.02)).sum())
        out["outside_rooms"] += int((valid & finite & ~inside).sum())
        out["objects_checked"] += int(valid.sum())
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--family", default="roomr")
    p.add_argument("--episodes", type=int, default=10000)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    per_seed = ds.SCENES[a.family]["train"] * ds.EPISODES_PER_SCENE[a.family]
    totals, left, seed, t0 = {}, a.episodes, 0, time.perf_counter()
    while left > 0:
        n = min(left, per_seed)
        arrays, _ = ds.generate(a.family, "train", n, seed=seed, workers=a.workers)
        for k, v in lost_objects(arrays, a.family).items():
            totals[k] = totals.get(k, 0) + v
        left -= n
        seed += 1
    result = {"family": a.family, "episodes": a.episodes, "seconds": time.perf_counter() - t0,
              "workers": a.workers or os.cpu_count(), **totals}
    print(json.dumps(result))
    if a.json:
        write_json_atomic(a.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
