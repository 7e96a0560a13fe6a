"""Scene generator, object library, template slots and the batched MJX model."""

import functools
import hashlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import dataset as ds
from eval.jobs.datasets import write_dataset
from envs import mjx_model, objects, template
from envs.fields import scene_fields
from envs.quiet_mjx import mjx
from envs.scene import CAPACITY, generate_scene


def test_object_library_has_20_families_of_mjx_safe_parts():
    assert objects.NUM_FAMILIES >= 20
    m, lay = template.template_model("roomr")
    used = {int(m.geom_type[g]) for g in lay.obj_parts.ravel()}
    assert used <= {int(mujoco_t) for mujoco_t in (
        template.mujoco.mjtGeom.mjGEOM_BOX, template.mujoco.mjtGeom.mjGEOM_SPHERE,
        template.mujoco.mjtGeom.mjGEOM_CAPSULE)}
    rng = np.random.default_rng(0)
    for fam in range(objects.NUM_FAMILIES):
        a, b = objects.sample_instance(rng, fam), objects.sample_instance(rng, fam)
        assert a.active.any()
        assert np.all(a.half_extents > 0)
        # instances of a family differ in size or colour
        assert not (np.allclose(a.size, b.size) and np.allclose(a.rgba, b.rgba))


@pytest.mark.parametrize("family", ["roomr", "mrmir"])
def test_scenes_respect_capacity_and_ranges(family):
    rng = np.random.default_rng(7)
    cap = CAPACITY[family]
    areas, counts = [], []
    for _ in range(12):
        s = generate_scene(rng, family)
        assert len(s.plan.walls) <= cap.walls and len(s.boxes) <= cap.boxes
        assert cap.min_objects <= len(s.objects) <= cap.max_objects
        areas.append(s.plan.area)
        counts.append(len(s.objects))
        if family == "mrmir":
            fams = [o.family for o in s.objects]
            assert max(np.bincount(fams)) >= 2  # a multi-instance family
    if family == "roomr":
        assert 9.0 <= min(areas) and max(areas) <= 60.0
    else:
        assert 2 <= max(generate_scene(rng, family).plan.num_rooms for _ in range(4))


def test_same_seed_same_bytes(tmp_path):
    a1, m1 = ds.generate("roomr", "val", episodes=3, seed=5, workers=1)
    a2, m2 = ds.generate("roomr", "val", episodes=3, seed=5, workers=1)
    write_dataset(tmp_path / "a", a1, m1)
    write_dataset(tmp_path / "b", a2, m2)
    for name in ("episodes.npz", "manifest.json"):
        h1 = hashlib.sha256((tmp_path / "a" / name).read_bytes()).hexdigest()
        h2 = hashlib.sha256((tmp_path / "b" / name).read_bytes()).hexdigest()
        assert h1 == h2
    a3, _ = ds.generate("roomr", "val", episodes=3, seed=6, workers=1)
    assert not np.array_equal(a1["goal_qpos"], a3["goal_qpos"])


def test_splits_use_disjoint_seeds():
    a, _ = ds.generate("roomr", "train", episodes=1, seed=0, workers=1)
    b, _ = ds.generate("roomr", "test", episodes=1, seed=0, workers=1)
    assert not np.array_equal(a["geom_size"], b["geom_size"])


def test_one_compiled_program_serves_every_episode(roomr_small):
    arrays, _ = roomr_small
    fn = mjx_model.batched_kinematics("roomr")

    def fields_of(rows):
        s = arrays["scene_index"][rows]
        return mjx_model.device_fields({k: arrays[k][s] for k in mjx_model.MODEL_FIELDS})

    rows_a, rows_b = np.array([0, 1]), np.array([55, 59])  # different scenes
    before = fn._cache_size()
    xa = fn(fields_of(rows_a), arrays["start_qpos"][rows_a])
    xb = fn(fields_of(rows_b), arrays["start_qpos"][rows_b])
    assert fn._cache_size() - before == 1  # one trace for both batches
    assert not np.allclose(np.asarray(xa[0]), np.asarray(xb[0]))
    # MJX kinematics agrees with MuJoCo's C kinematics of the standalone scene
    e = 55
    s = arrays["scene_index"][e]
    f = {k: arrays[k][s] for k in ds.SCENE_KEYS}
    xpos_c, xmat_c = mjx_model.c_kinematics("roomr", f, arrays["start_qpos"][e].astype(float))
    np.testing.assert_allclose(np.asarray(xb[0][0]), xpos_c, atol=2e-4)
    np.testing.assert_allclose(np.asarray(xb[1][0]), xmat_c, atol=2e-4)


def test_unused_slots_are_parked_and_invisible(roomr_small):
    arrays, _ = roomr_small
    _, lay = template.template_model("roomr")
    rgba = arrays["geom_rgba"][0]
    valid = arrays["obj_valid"][0]
    for i in np.flatnonzero(~valid):
        assert np.all(rgba[lay.obj_parts[i], 3] == 0)
        a = lay.obj_qpos[i]
        assert np.linalg.norm(arrays["start_qpos"][0, a:a + 2]) > 100  # far from every room
    assert np.all(rgba[lay.obj_collision, 3] == 0)  # collision boxes are never drawn


def test_scene_fields_fill_the_template():
    rng = np.random.default_rng(3)
    s = generate_scene(rng, "roomr")
    f = scene_fields(s, rng).as_dict()
    _, lay = template.template_model("roomr")
    assert f["obj_valid"].sum() == len(s.objects)
    assert f["open_valid"].sum() == len(s.openables)
    np.testing.assert_allclose(f["geom_size"][lay.obj_collision[0]], s.objects[0].half_extents)
    assert all(isinstance(v, np.ndarray) for v in f.values())  # plain dict of arrays


def test_apartments_with_different_room_counts_share_one_trace():
    a, _ = ds.generate("mrmir", "val", episodes=3, seed=0, workers=1)
    counts = [(~np.isnan(r[:, 0])).sum() for r in a["room_rects"]]
    rows = np.array([0, 1]) if counts[0] != counts[1] else np.array([0, 2])
    fn = mjx_model.batched_kinematics("mrmir")
    before = fn._cache_size()
    for rr in (rows, rows[::-1]):
        s = a["scene_index"][rr]
        f = mjx_model.device_fields({k: a[k][s] for k in mjx_model.MODEL_FIELDS})
        out = fn(f, a["start_qpos"][rr])
        assert np.all(np.isfinite(np.asarray(out[0])))
    assert fn._cache_size() - before == 1


def test_flat_kinematics_equals_mjx_and_c_kinematics(roomr_small):
    """`mjx_model.kinematics` (the flat templates' own arithmetic) against `mjx.kinematics`
    on rooms and apartments, goal and start states, and against MuJoCo's C kinematics."""
    m2, _ = ds.generate("mrmir", "val", episodes=2, seed=0, workers=1)
    for family, arrays in (("roomr", roomr_small[0]), ("mrmir", m2)):
        mx = mjx_model.template(family)
        assert mjx_model._joint_layout(mx) is not None  # the fast path is taken
        rows = np.arange(2)
        s = arrays["scene_index"][rows]
        f = mjx_model.device_fields({k: arrays[k][s] for k in mjx_model.MODEL_FIELDS})
        # jitted: op by op, the two kinematics dispatched ~3,000 small programs (30 s more)
        fast_fn = jax.jit(jax.vmap(functools.partial(mjx_model.kinematics, mx)))
        ref_fn = jax.jit(jax.vmap(functools.partial(mjx_model.mjx_kinematics, mx)))
        for qpos in (arrays["start_qpos"][rows], arrays["goal_qpos"][s]):
            fast, ref = fast_fn(f, qpos), ref_fn(f, qpos)
            for a, b in zip(fast, ref):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-5)
        scene = {k: arrays[k][s[1]] for k in ds.SCENE_KEYS}
        xpos_c, xmat_c = mjx_model.c_kinematics(family, scene, qpos[1].astype(float))
        np.testing.assert_allclose(np.asarray(fast[0][1]), xpos_c, atol=2e-4)
        np.testing.assert_allclose(np.asarray(fast[1][1]), xmat_c, atol=2e-4)


def test_kinematics_falls_back_to_mjx_for_other_trees():
    xml = """<mujoco><worldbody><body><joint type="hinge"/><geom size=".1"/>
      <body pos="0 0 1"><joint type="slide"/><geom size=".1"/></body></body>
      </worldbody></mujoco>"""
    mx = mjx.put_model(mujoco.MjModel.from_xml_string(xml))
    assert mjx_model._joint_layout(mx) is None  # a body two levels down
    fields = {k: getattr(mx, k) for k in mjx_model.MODEL_FIELDS}
    out = mjx_model.kinematics(mx, fields, jnp.array([0.3, 0.2]))
    ref = mjx_model.mjx_kinematics(mx, fields, jnp.array([0.3, 0.2]))
    np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(ref[0]))
