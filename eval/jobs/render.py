"""`cavr render`: one episode's start view and everything needed to check it with MuJoCo alone.

Writes `scene.xml` (standalone MJCF, the stage's state as keyframe `state`), `camera.json`,
`depth.npy`, `rgb.png` and `objects.json` (goal and current oriented-box corners, openness and
the RoomR energy of every tracked object).
"""

from __future__ import annotations

import io
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from envs import dataset as ds
from envs import metrics as mt
from envs import mjx_model, observe, truth
from envs import template as tp
from envs.camera import CameraConfig, camera_rotation
from envs.tasks import energies
from eval.errors import UsageError
from eval.jobs.files import write_bytes_atomic
from eval.jobs.datasets import check_writable, get_dataset

STAGES = ("walkthrough", "unshuffle")


def _corners(lay, fields, family, qpos):
    """(N + O, 8, 3) corners of every tracked object's oriented box at `qpos`."""
    state = truth.metric_state(lay, fields, jnp.asarray(qpos, jnp.float32))
    obj = np.asarray(jax_vmap_corners(state["center"], state["rotation"],
                                      state["half_extents"]))[: lay.cap.objects]
    xpos, xmat = mjx_model.c_kinematics(family, fields, np.asarray(qpos, float))
    g = lay.openable_geoms
    half = np.asarray(fields["geom_size"])[g]
    opn = np.asarray(jax_vmap_corners(jnp.asarray(xpos[g], jnp.float32),
                                      jnp.asarray(xmat[g], jnp.float32),
                                      jnp.asarray(half, jnp.float32)))
    return np.concatenate([obj, opn], 0)


def jax_vmap_corners(c, r, h):
    return jax.vmap(mt.box_corners)(c, r, h)


def run(args) -> int:
    if args.stage not in STAGES:
        raise UsageError(f"Unknown stage '{args.stage}'; known: {', '.join(STAGES)}.")
    if args.resolution <= 0:
        raise UsageError(f"--resolution must be a positive number of pixels, got {args.resolution}.")
    total = ds.check_request(args.dataset, args.split, None)
    if not 0 <= args.episode < total:
        raise UsageError(f"--episode must be between 0 and {total - 1} for "
                         f"{args.dataset}/{args.split}, got {args.episode}.")
    check_writable(args.out)
    arrays, manifest = get_dataset(args.dataset, args.split, args.episode + 1, args.seed,
                                   args.data, args.level)
    family = ds.template_family_of(manifest)
    rows = np.flatnonzero(arrays["episode_id"] == args.episode)
    if len(rows) == 0:
        raise UsageError(f"Episode {args.episode} is not in the dataset.")
    f = ds.episode_fields(arrays, int(rows[0]))
    _, lay = tp.template_model(family)
    goal_q = np.asarray(f["goal_qpos"], np.float32)
    cur_q = goal_q if args.stage == "walkthrough" else np.asarray(f["start_qpos"], np.float32)
    cfg = CameraConfig(resolution=args.resolution, fovy_deg=args.fovy)
    pose = observe.agent_pose(f["agent_start"])
    frame = observe.batched_render(family, cfg)(
        {k: v[None] for k, v in observe.device_fields(f).items()}, jnp.asarray(cur_q)[None],
        jnp.asarray(pose)[None])
    depth = np.asarray(frame["depth"][0], np.float32)
    rgb = np.asarray(frame["rgb"][0], np.uint8)

    write_bytes_atomic(os.path.join(args.out, "scene.xml"),
           tp.template_xml(family, f, keyframes={"state": cur_q.astype(float)}).encode())
    camera = {"position": pose[:3].tolist(),
              "rotation": np.asarray(camera_rotation(jnp.asarray(pose))).tolist(),
              "rotation_convention": "camera-to-world; columns are right, up, backward",
              "fovy_deg": cfg.fovy_deg, "width": cfg.width, "height": cfg.height,
              "depth": "ray", "max_range": cfg.max_range,
              "pose": pose.tolist(), "stage": args.stage, "episode": args.episode,
              "dataset": family, "split": args.split}
    write_bytes_atomic(os.path.join(args.out, "camera.json"), (json.dumps(camera, indent=2) + "\n").encode())
    buf = _npy_bytes(depth)
    write_bytes_atomic(os.path.join(args.out, "depth.npy"), buf)
    png = io.BytesIO()
    Image.fromarray(rgb).save(png, format="PNG")
    write_bytes_atomic(os.path.join(args.out, "rgb.png"), png.getvalue())

    e = energies(family, f, goal_q, cur_q)
    goal_c = _corners(lay, f, family, goal_q)
    cur_c = _corners(lay, f, family, cur_q)
    open_now = np.asarray(truth.openness(lay, f, jnp.asarray(cur_q)))
    open_goal = np.asarray(truth.openness(lay, f, jnp.asarray(goal_q)))
    objects = []
    names = [f"obj{i}" for i in range(lay.cap.objects)]
    names += [f"slide{i}" for i in range(lay.cap.slides)]
    names += [f"hinge{i}" for i in range(lay.cap.hinges)]
    valid = np.concatenate([f["obj_valid"], f["open_valid"]]).astype(bool)
    for k in np.flatnonzero(valid):
        is_obj = k < lay.cap.objects
        o = k - lay.cap.objects
        objects.append({
            "name": names[k], "pickupable": bool(is_obj),
            "goal_corners": goal_c[k].tolist(), "current_corners": cur_c[k].tolist(),
            "goal_openness": None if is_obj else float(open_goal[o]),
            "current_openness": None if is_obj else float(open_now[o]),
            "energy": float(e[k]),
        })
    doc = {"corner_order": "corner k has local signs x from bit 0, y from bit 1, z from bit 2 "
           "(0 -> -1, 1 -> +1)", "objects": objects, "total_energy": float(e.sum())}
    write_bytes_atomic(os.path.join(args.out, "objects.json"), (json.dumps(doc, indent=1) + "\n").encode())
    print(f"wrote {args.stage} view of {family}/{args.split} episode {args.episode} to "
          f"{args.out} (energy {e.sum():.3f})")
    return 0


def _npy_bytes(a: np.ndarray) -> bytes:
    import io

    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()
