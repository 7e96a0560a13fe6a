"""Can a changed object be seen from some reachable agent pose? (MuJoCo's own `mj_ray`.)"""

from __future__ import annotations

import mujoco
import numpy as np

from envs import navigation as nav

MIN_PITCH, MAX_PITCH = np.deg2rad(-60.0), np.deg2rad(30.0)
HALF_FOV = np.deg2rad(45.0)


def body_visible(model: mujoco.MjModel, data: mujoco.MjData, body: int, points: np.ndarray,
                 cells: np.ndarray, max_cells: int = 48) -> bool:
    """True when a ray from the camera at some cell first hits `body` at one of `points`.

    Args:
      model, data: the scene (forward kinematics done).
      body: body id of the object.
      points: (P, 3) target points on the object (e.g. centre and top).
      cells: (K, 2) reachable agent positions; the nearest `max_cells` are tried.
      max_cells: how many cells to try.
    """
    if len(cells) == 0:
        return False
    order = np.argsort(np.linalg.norm(cells - points[0, :2], axis=1))[:max_cells]
    geomid = np.zeros(1, np.int32)
    for c in cells[order]:
        cam = np.array([c[0], c[1], nav.CAMERA_HEIGHT])
        for p in points:
            v = p - cam
            dist = np.linalg.norm(v)
            pitch = np.arctan2(v[2], np.linalg.norm(v[:2]))
            if dist < 1e-6 or not (MIN_PITCH - HALF_FOV < pitch < MAX_PITCH + HALF_FOV):
                continue
            mujoco.mj_ray(model, data, cam, v / dist, None, 1, -1, geomid)
            if geomid[0] >= 0 and model.geom_bodyid[geomid[0]] == body:
                return True
    return False
