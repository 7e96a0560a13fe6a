"""The ray caster on generated rooms against MuJoCo's own mj_ray, and `cavr render`."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import dataset as ds
from eval.jobs.datasets import write_dataset
from envs import observe
from envs import template as tp
from envs.camera import CameraConfig

RES = 20


def _mj_ray_depth(m, d, pos, rot, res, fovy, max_range):
    f = (res / 2) / np.tan(np.deg2rad(fovy) / 2)
    depth = np.zeros((res, res))
    ids = np.zeros((res, res), int)
    gid = np.zeros(1, np.int32)
    for i in range(res):
        for j in range(res):
            v = rot @ np.array([j + 0.5 - res / 2, -(i + 0.5 - res / 2), -f])
            t = mujoco.mj_ray(m, d, pos, v / np.linalg.norm(v), None, 1, -1, gid)
            depth[i, j] = max_range if t < 0 or t > max_range else t
            ids[i, j] = gid[0] if t >= 0 else -1
    return depth, ids


def _off_edge(ids):
    pad = np.pad(ids, 1, mode="edge")
    same = np.ones_like(ids, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            same &= pad[1 + di:1 + di + ids.shape[0], 1 + dj:1 + dj + ids.shape[1]] == ids
    return same


def test_fast_path_matches_mj_ray_on_generated_rooms(roomr_small):
    arrays, _ = roomr_small
    cfg = CameraConfig(resolution=RES)
    fn = observe.batched_render("roomr", cfg)
    # walkthrough and unshuffle of an episode with an openness change, and one with moves
    cases = []
    for e in (1, 2, 55):
        f = ds.episode_fields(arrays, e)
        for q in (f["goal_qpos"], f["start_qpos"]):
            for yaw_step in (0, 1, 2, 3):
                pose = observe.agent_pose(f["agent_start"])
                pose[3] = yaw_step * np.pi / 2
                pose[4] = -np.pi / 6 if yaw_step % 2 else 0.0  # look down at shelves too
                cases.append((f, q, pose))
    batch = {k: jnp.stack([observe.device_fields(c[0])[k] for c in cases])
             for k in observe.device_fields(cases[0][0])}
    out = fn(batch, jnp.asarray(np.stack([c[1] for c in cases]), jnp.float32),
             jnp.asarray(np.stack([c[2] for c in cases])))
    depth = np.asarray(out["depth"])
    assert np.all(np.isfinite(depth)) and np.all(depth > 0)
    assert np.all(depth <= cfg.max_range)
    total_off, total = 0, 0
    for k, (f, q, pose) in enumerate(cases):
        m = mujoco.MjModel.from_xml_string(tp.template_xml("roomr", f))
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        from envs.camera import camera_rotation
        rot = np.asarray(camera_rotation(jnp.asarray(pose)), float)
        ref, ids = _mj_ray_depth(m, d, pose[:3].astype(float), rot, RES, cfg.fovy_deg,
                                 cfg.max_range)
        off = _off_edge(ids)
        np.testing.assert_allclose(depth[k][off], ref[off], atol=1e-4)
        total_off += off.sum()
        total += off.size
    assert total_off / total > 0.6


def test_render_command_writes_checkable_files(tmp_path, roomr_small):
    arrays, manifest = roomr_small
    data = tmp_path / "data"
    write_dataset(data, arrays, manifest)
    out = tmp_path / "view"
    r = subprocess.run([sys.executable, "-m", "eval.cli.main", "render", "--data", str(data),
                        "--split", "val", "--episode", "3", "--stage", "unshuffle",
                        "--resolution", "16", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for name in ("scene.xml", "camera.json", "depth.npy", "rgb.png", "objects.json"):
        assert (out / name).exists()
    cam = json.loads((out / "camera.json").read_text())
    m = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("state").id)
    mujoco.mj_forward(m, d)
    ref, ids = _mj_ray_depth(m, d, np.array(cam["position"]), np.array(cam["rotation"]),
                             cam["height"], cam["fovy_deg"], cam["max_range"])
    depth = np.load(out / "depth.npy", allow_pickle=False)
    off = _off_edge(ids)
    np.testing.assert_allclose(depth[off], ref[off], atol=1e-4)
    objs = json.loads((out / "objects.json").read_text())
    energies = [o["energy"] for o in objs["objects"]]
    assert abs(sum(energies) - float(arrays["start_energy"][3])) < 1e-4
    for o in objs["objects"]:
        assert np.asarray(o["goal_corners"]).shape == (8, 3)
        if o["energy"] == 0 and o["pickupable"]:
            np.testing.assert_allclose(o["goal_corners"], o["current_corners"], atol=0.02)
    bad = subprocess.run([sys.executable, "-m", "eval.cli.main", "render", "--data", str(data),
                          "--episode", "999999", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--episode must be between" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "eval.cli.main", "render", "--episode", "0",
                          "--resolution", "0", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--resolution" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "eval.cli.main", "render", "--episode", "0",
                          "--stage", "sideways", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "Unknown stage 'sideways'" in bad.stderr
    assert not os.path.exists(tmp_path / "x" / "depth.npy")


def test_reference_path_and_agent_geometry_on_a_generated_room(roomr_small):
    """The mjx.ray reference agrees with the fast path on a generated room, and the agent's
    own back-projection (cavr_jax.geometry) puts floor pixels on the floor."""
    from cavr_jax import geometry
    from envs import env as E

    arrays, _ = roomr_small
    task = jax.tree_util.tree_map(lambda x: x[0], E.tasks_from_dataset(arrays, [1]))
    frames = {}
    for name in ("fast", "ref"):
        cfg = E.EnvConfig("roomr", CameraConfig(resolution=RES), renderer=name)
        s = jax.jit(lambda t, c=cfg: E.reset(c, t, E.UNSHUFFLE))(task)
        frames[name] = (np.asarray(s.obs.depth), np.asarray(s.sim.geom_id))
        pose = s.obs.pose
    off = _off_edge(frames["ref"][1])
    np.testing.assert_allclose(frames["fast"][0][off], frames["ref"][0][off], atol=1e-4)
    depth, gid = frames["fast"]
    pts = np.asarray(geometry.depth_to_world(jnp.asarray(depth), pose,
                                             geometry.Intrinsics(RES, RES)))
    floor = gid == tp.template_model("roomr")[1].floor
    assert floor.any()
    np.testing.assert_allclose(pts[floor][:, 2], 0.0, atol=1e-4)


def test_render_capacity_skips_parked_geoms_and_changes_nothing(roomr_small):
    import functools

    from envs import mjx_model
    from envs.render import render

    arrays, _ = roomr_small
    cap = observe.render_capacity("roomr", arrays["geom_rgba"])
    m, lay = tp.template_model("roomr")
    assert sum(cap) < m.ngeom - len(lay.obj_collision)  # parked geoms are not tested
    mx = mjx_model.template("roomr")
    cfg = CameraConfig(resolution=RES)

    def one(f, q, pose, capacity, search):
        xpos, xmat, _ = mjx_model.kinematics(mx, f, q)
        return render(xpos, xmat, observe.room_table("roomr", f, capacity), pose, cfg,
                      **search)

    eps = [0, 2, 55, 60]
    fs = [ds.episode_fields(arrays, e) for e in eps]
    batch = {k: jnp.stack([observe.device_fields(f)[k] for f in fs])
             for k in observe.device_fields(fs[0])}
    q = jnp.asarray(np.stack([f["start_qpos"] for f in fs]), jnp.float32)
    poses = np.stack([observe.agent_pose(f["agent_start"]) for f in fs])
    poses[:, 3] += np.arange(len(eps)) * np.pi / 2
    for search in ({"chunk": 1}, {"chunk": None}, {"kernel": "pallas"}):
        full, culled = (jax.jit(jax.vmap(functools.partial(one, capacity=c, search=search)))(
            batch, q, jnp.asarray(poses)) for c in (None, cap))
        np.testing.assert_array_equal(np.asarray(culled["geom_id"]), np.asarray(full["geom_id"]))
        # depth: within the key's bin, 2^(b - 24) relative with b = 8 bits for 178 geoms
        np.testing.assert_allclose(np.asarray(culled["depth"]), np.asarray(full["depth"]),
                                   rtol=2.0 ** -16)
        # colour: rounding to uint8 (and a texture stripe edge) may flip a few values
        diff = np.abs(np.asarray(culled["rgb"], int) - np.asarray(full["rgb"], int))
        assert (diff == 0).mean() > 0.99 and (diff <= 1).mean() > 0.995


def test_tile_culling_keeps_every_winner(roomr_small):
    """The culled Pallas kernel skips most (tile, geom) pairs of a generated room, never the
    geom a pixel sees (the scan's winner), and gives the scan's frame; so does the kernel
    that also shades."""
    from envs import mjx_model
    from envs.camera import camera_basis
    from envs.raycast_core import candidate_groups
    from envs.raycast_pallas import TileSpec, tile_visits
    from envs.render import render

    arrays, _ = roomr_small
    cap = observe.render_capacity("roomr", arrays["geom_rgba"])
    mx = mjx_model.template("roomr")
    cfg = CameraConfig(resolution=32)
    tile = 8
    fractions = []
    for ep, turn in ((3, 0.0), (57, 2.0)):
        f = ds.episode_fields(arrays, ep)
        dev = observe.device_fields(f)
        xpos, xmat, _ = mjx_model.kinematics(mx, dev, jnp.asarray(f["start_qpos"], jnp.float32))
        table = observe.room_table("roomr", dev, cap)
        pose = np.asarray(observe.agent_pose(f["agent_start"]), np.float32)
        pose[3] += turn
        pose = jnp.asarray(pose)
        searches = ({}, {"kernel": "pallas", "tiles": TileSpec(tile=tile)},
                    {"kernel": "pallas-shade"})
        scan, kernel, whole = (jax.jit(render, static_argnames=("kernel", "tiles"))(
            xpos, xmat, table, pose, cfg, **kw) for kw in searches)
        np.testing.assert_array_equal(np.asarray(kernel["geom_id"]), np.asarray(scan["geom_id"]))
        np.testing.assert_array_equal(np.asarray(kernel["depth"]), np.asarray(scan["depth"]))
        # the whole frame in one kernel (envs.render_pallas): the same frame, up to rounding
        np.testing.assert_array_equal(np.asarray(whole["geom_id"]), np.asarray(scan["geom_id"]))
        np.testing.assert_allclose(np.asarray(whole["depth"]), np.asarray(scan["depth"]),
                                   rtol=1e-6)
        np.testing.assert_allclose(np.asarray(whole["normal"]), np.asarray(scan["normal"]),
                                   atol=1e-5)
        diff = np.abs(np.asarray(whole["rgb"], int) - np.asarray(scan["rgb"], int))
        assert (diff == 0).mean() > 0.99 and diff.max() <= 1
        basis = camera_basis(pose)
        seen = tile_visits(xpos, xmat, table, pose[:3], basis, 32, 32, cfg.focal_px, tile)
        groups, _ = candidate_groups(xpos, xmat, table, pose[:3], basis)
        ids = np.concatenate([np.asarray(g["ids"]) for g in groups])
        gid = np.asarray(scan["geom_id"])
        rows, cols = np.nonzero(gid >= 0)
        cand = np.array([np.nonzero(ids == g)[0][0] for g in gid[rows, cols]])
        assert seen[(rows // tile) * (32 // tile) + cols // tile, cand].all()
        fractions.append(seen.mean())
    assert max(fractions) < 0.5  # most pairs are culled
