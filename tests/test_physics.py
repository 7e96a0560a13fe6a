"""Batched MJX settling against MuJoCo's C settling of the same scenes."""

import jax.numpy as jnp
import numpy as np

from envs import dataset as ds
from envs import mjx_model, physics
from envs import template as tp
from envs.settle import Settler


def test_mjx_settle_agrees_with_c_and_flags_invalid_states(roomr_small):
    arrays, _ = roomr_small
    rows = [0, 55]
    f = [ds.episode_fields(arrays, r) for r in rows]
    fields = {k: jnp.stack([mjx_model.device_fields(x)[k] for x in f])
              for k in mjx_model.MODEL_FIELDS}
    fields["room_rects"] = jnp.asarray(np.stack([x["room_rects"] for x in f]), jnp.float32)
    _, lay = tp.template_model("roomr")
    q0 = np.stack([x["start_qpos"] for x in f]).astype(np.float32)
    lifted = q0.copy()  # every object 3 cm above its resting pose: it must fall back
    for b in range(2):
        for i in np.flatnonzero(f[b]["obj_valid"]):
            lifted[b, lay.obj_qpos[i] + 2] += 0.03
    active = jnp.asarray(np.stack([x["obj_valid"] for x in f]).astype(bool))
    fn = physics.batched_settle("roomr", 300)
    q, ok, _ = fn(fields, jnp.asarray(lifted), active)
    q = np.asarray(q)
    assert np.all(np.asarray(ok))
    for b in range(2):
        valid = np.flatnonzero(f[b]["obj_valid"])
        adr = lay.obj_qpos[valid][:, None] + np.arange(3)
        rects = f[b]["room_rects"][~np.isnan(f[b]["room_rects"][:, 0])]
        c = Settler("roomr", f[b], rects).settle(lifted[b].astype(float))
        assert c.valid
        np.testing.assert_allclose(q[b][adr], c.qpos[adr], atol=3e-3)
        np.testing.assert_allclose(q[b][adr], q0[b][adr], atol=3e-3)
    # an object pushed below the floor and one thrown outside the rooms make a room invalid
    bad = lifted.copy()
    i0 = int(np.flatnonzero(f[0]["obj_valid"])[0])
    bad[0, lay.obj_qpos[i0]:lay.obj_qpos[i0] + 3] = [1.0, 1.0, -1.0]
    i1 = int(np.flatnonzero(f[1]["obj_valid"])[0])
    bad[1, lay.obj_qpos[i1]:lay.obj_qpos[i1] + 3] = [-50.0, -50.0, 0.5]
    _, ok_bad, _ = fn(fields, jnp.asarray(bad), active)
    assert not np.any(np.asarray(ok_bad))


def test_generator_with_batched_mjx_physics(monkeypatch):
    from eval.jobs.generation_check import lost_objects

    monkeypatch.setattr(ds, "MJX_SETTLE_STEPS", 60)  # short settle keeps the test quick
    a, m = ds.generate("roomr", "val", episodes=2, seed=3, workers=1, physics="mjx")
    assert m["physics"] == "mjx"
    lost = lost_objects(a, "roomr")
    assert lost["below_floor"] == lost["outside_rooms"] == lost["non_finite"] == 0
    c, _ = ds.generate("roomr", "val", episodes=2, seed=3, workers=1)
    # same placements, settled by the other engine: equal to a few millimetres
    assert np.abs(a["start_qpos"] - c["start_qpos"]).max() < 5e-3
