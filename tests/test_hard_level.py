"""The generator's hard level (`envs.levels`): its own template, what it adds, its statistics
against independent counts, feasible tasks, the CLI, and the standard level left as it was."""

import hashlib
import json

import numpy as np
import pytest

from cli_helpers import cli, one_sentence
from envs import dataset as ds
from envs import levels as lv
from envs import objects as ob
from envs import template as tp
from envs.fields import scene_fields
from envs.scene import CAPACITY, generate_scene
from envs.stats import dataset_stats
from eval.jobs.datasets import write_dataset
from eval.jobs.feasibility_check import check_episode


@pytest.fixture(scope="module")
def hard_small():
    """One hard roomr scene's 50 val episodes (about 15 s on a CPU core)."""
    return ds.generate("roomr", "val", episodes=50, seed=0, workers=1, level="hard")


def _scene_digest(family, seed):
    rng = np.random.default_rng(seed)
    f = scene_fields(generate_scene(rng, family), rng).as_dict()
    h = hashlib.sha256()
    for k in sorted(f):
        h.update(k.encode())
        h.update(np.round(np.asarray(f[k], float), 6).tobytes())
    return h.hexdigest()[:16]


def test_the_standard_level_draws_what_it_drew_before_levels():
    """Digests of standard scenes and templates as the code before the hard level made them
    (session 12's generator, run separately): adding a level changed nothing of standard."""
    assert [_scene_digest("roomr", s) for s in (0, 1)] == ["7122e0353f17c14a", "90c21c0f8e837cf6"]
    assert [_scene_digest("mrmir", s) for s in (0, 1)] == ["8caa4305af8b243e", "267bbc13e4b24170"]
    for fam, digest in (("roomr", "6a3ab928a74fbd4d"), ("mrmir", "78479bea24683307")):
        assert hashlib.sha256(tp.template_xml(fam).encode()).hexdigest()[:16] == digest


def test_template_families_and_their_slots():
    assert lv.template_family("roomr", "hard") == "roomr_hard"
    assert lv.task_family("mrmir_hard") == "mrmir" and lv.level_of("mrmir_hard") == "hard"
    with pytest.raises(ValueError, match="Unknown level 'easy'"):
        lv.template_family("roomr", "easy")
    for fam in ("roomr", "mrmir"):
        _, std = tp.template_model(fam)
        m, hard = tp.template_model(lv.template_family(fam, "hard"))
        assert std.clutter_parts.shape == (0, ob.NUM_PARTS)
        assert hard.clutter_parts.shape == (CAPACITY[fam + "_hard"].clutter, ob.NUM_PARTS)
        assert hard.num_openables > std.num_openables
        # clutter is static: its geoms belong to the world body
        assert (m.geom_bodyid[hard.clutter_parts.ravel()] == 0).all()


def test_hard_scenes_use_the_palette_and_fill_clutter_slots():
    rng = np.random.default_rng(3)
    sc = generate_scene(rng, "roomr_hard")
    f = scene_fields(sc, rng).as_dict()
    _, lay = tp.template_model("roomr_hard")
    palette = np.array([p[1] for p in lv.PALETTE])
    for i, inst in enumerate(sc.objects):  # each object's body is in its material's colour
        base = palette[sc.obj_material[i]]
        cols = inst.rgba[inst.active, :3]
        assert np.isclose(cols, base, atol=0.04).all(1).any(), ob.FAMILY_NAMES[inst.family]
    shown = f["geom_rgba"][lay.clutter_parts, 3] > 0  # (C, 4)
    assert shown.any(1).sum() == len(sc.clutter) == int(f["clutter_valid"].sum()) >= 10
    # clutter rests on furniture (never the floor) and is where the fields say
    assert (sc.clutter_pos[:, 2] > 0.05).all()
    assert np.allclose(f["clutter_pos"][:len(sc.clutter)], sc.clutter_pos)


def _independent_lookalikes(arrays, e):
    """Per moved object of row e: another object or clutter item shows the same family with
    the same colour and texture (from the rendered fields, not the palette indices)."""
    _, lay = tp.template_model("roomr_hard")
    s = arrays["scene_index"][e]
    rgba, tex = arrays["geom_rgba"][s], arrays["geom_texture"][s]

    def look(parts):
        g = parts[rgba[parts, 3] > 0][0]
        return np.round(np.concatenate([rgba[g, :3], tex[g, :3]]), 5)

    fam = arrays["obj_family"][s]
    items = [(int(fam[i]), look(lay.obj_parts[i])) for i in np.flatnonzero(arrays["obj_valid"][s])]
    for c in np.flatnonzero(arrays["clutter_valid"][s]):
        items.append((int(arrays["clutter_family"][s][c]), look(lay.clutter_parts[c])))
    out = []
    for i in np.flatnonzero(arrays["moved"][e]):
        me = (int(fam[i]), look(lay.obj_parts[i]))
        out.append(sum(f == me[0] and np.array_equal(lk, me[1]) for f, lk in items) > 1)
    return out


def test_hard_statistics_against_independent_counts(hard_small):
    arrays, manifest = hard_small
    assert manifest["level"] == "hard"
    st = dataset_stats(arrays, "roomr", "hard")
    alike = [a for e in range(len(arrays["episode_id"])) for a in _independent_lookalikes(arrays, e)]
    assert st["frac_moved_with_lookalike"] == pytest.approx(np.mean(alike))
    _, lay = tp.template_model("roomr_hard")
    rgba = arrays["geom_rgba"][0]
    assert st["clutter_per_room_mean"] == (rgba[lay.clutter_parts, 3] > 0).any(1).sum()
    assert st["openables_per_room_mean"] == arrays["open_valid"][0].sum() >= 5
    # inside: a moved object above a cupboard shelf sits behind the door of that shelf
    assert 0 < st["frac_rooms_with_change_inside_openable"] <= 1
    std = dataset_stats(*ds.generate("roomr", "val", episodes=2, seed=0, workers=1)[:1], "roomr")
    assert std["clutter_per_room_mean"] == 0 and std["frac_moved_with_lookalike"] == 0


def test_hard_tasks_are_feasible_including_changes_inside_cupboards(hard_small):
    """The independent check (MuJoCo's mj_ray from reachable cells) on the episodes whose
    moved object starts or ends inside a cupboard: every change can be seen."""
    arrays, _ = hard_small
    _, lay = tp.template_model("roomr_hard")
    box, used = arrays["inside_box"][0], arrays["inside_open"][0] >= 0
    adr = lay.obj_qpos[:, None] + np.arange(3)

    def inside(q):
        p = q[adr]
        return (np.all((p[:, None] > box[None, :, :3]) & (p[:, None] < box[None, :, 3:]), -1)
                & used).any(-1)

    rows = [e for e in range(len(arrays["episode_id"]))
            if (arrays["moved"][e] & (inside(arrays["start_qpos"][e])
                                      | inside(arrays["goal_qpos"][0]))).any()]
    assert rows, "no episode of the scene changes something inside a cupboard"
    for e in rows[:4]:
        recs = check_episode("roomr_hard", ds.episode_fields(arrays, e))
        assert recs and all(r["feasible"] for r in recs), (e, recs)


def test_cli_level_option(tmp_path, hard_small):
    arrays, manifest = hard_small
    write_dataset(tmp_path / "hard", arrays, manifest)
    r = cli("dataset-stats", "--data", str(tmp_path / "hard"), "--level", "hard", "--json")
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert st["level"] == "hard" and st["clutter_per_room_mean"] >= 10
    r = cli("dataset-stats", "--data", str(tmp_path / "hard"))
    assert one_sentence(r) and "level hard, not standard; pass --level hard" in r.stderr
    r = cli("eval", "--level", "easy")
    assert one_sentence(r) and "--level" in r.stderr and "easy" in r.stderr


def test_hard_rooms_render_their_clutter(hard_small):
    """The renderer draws a hard room's clutter (static geoms of the hard template) from where
    the agent can stand."""
    import jax.numpy as jnp

    from envs import observe
    from envs.camera import CameraConfig

    arrays, _ = hard_small
    f = ds.episode_fields(arrays, 0)
    _, lay = tp.template_model("roomr_hard")
    cells = np.argwhere(f["reachable"])[::7][:6]
    poses = np.array([[0.25 * i, 0.25 * j, 1.5, h * np.pi / 2, -np.pi / 6] for i, j in cells
                      for h in range(4)], np.float32)
    dev = observe.device_fields(f)
    frames = observe.batched_render("roomr_hard", CameraConfig(resolution=24))(
        {k: jnp.broadcast_to(v, (len(poses),) + v.shape) for k, v in dev.items()},
        jnp.broadcast_to(jnp.asarray(f["goal_qpos"], jnp.float32), (len(poses), lay.nq)),
        jnp.asarray(poses))
    gid = np.asarray(frames["geom_id"])
    assert np.isin(gid, lay.clutter_parts.ravel()).sum() > 0
    assert np.isin(gid, lay.obj_parts.ravel()).sum() > 0
