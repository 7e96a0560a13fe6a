"""The independent feasibility check of generated tasks (`eval.jobs.feasibility_check`)."""

import json

import numpy as np
import pytest

from envs import dataset as ds
from envs import template as tp
from eval.jobs import feasibility_check as fc
from eval.jobs.datasets import write_dataset

N = 3  # episodes 0 and 2 move one object; episode 1 changes an openable (scene permitting)


@pytest.fixture(scope="module")
def tiny():
    return ds.generate("roomr", "val", episodes=N, seed=0, workers=1)


def _fields(arrays, row):
    """A private, writable copy of one episode's fields."""
    return {k: np.array(v, copy=True) for k, v in ds.episode_fields(arrays, row).items()}


def _moved_row(arrays):
    return next(r for r in range(N) if arrays["moved"][r].any())


def _rec(recs, slot, which):
    (r,) = [x for x in recs if x["slot"] == slot and x["which"] == which]
    return r


def _open_spot(f, slot):
    """Puts moved object `slot` on the floor at a reachable cell away from every other object;
    returns the object's new centre."""
    _, lay = tp.template_model("roomr")
    cells = fc.reachable_cells(f["reachable"])
    q = f["start_qpos"]
    others = np.array([q[lay.obj_qpos[i]:lay.obj_qpos[i] + 2]
                       for i in np.flatnonzero(f["obj_valid"]) if i != slot])
    free = cells[np.min(np.linalg.norm(cells[:, None] - others[None], axis=-1), 1) > 0.8]
    assert len(free), "no reachable cell away from the objects"
    a = lay.obj_qpos[slot]
    q[a:a + 3] = [free[0, 0], free[0, 1], f["obj_half"][slot][2] + 0.01]
    q[a + 3:a + 7] = [1, 0, 0, 0]
    return q[a:a + 3].copy()


def test_every_change_gets_a_record(tiny):
    arrays, _ = tiny
    for r in range(N):
        f = ds.episode_fields(arrays, r)
        recs = fc.check_episode("roomr", f)
        moved = [f"obj{i}" for i in np.flatnonzero(f["moved"])]
        assert sorted(x["slot"] for x in recs if x["which"] == "goal") == sorted(moved)
        assert sum(x["which"] == "start" for x in recs) == len(moved) + int(f["open_changed"].sum())


def test_object_in_the_open_is_feasible_and_far_outside_is_not(tiny):
    arrays, _ = tiny
    r = _moved_row(arrays)
    i = int(np.flatnonzero(arrays["moved"][r])[0])
    f = _fields(arrays, r)
    _open_spot(f, i)
    rec = _rec(fc.check_episode("roomr", f), f"obj{i}", "start")
    assert rec["feasible"] and rec["cells"] > 0

    _, lay = tp.template_model("roomr")
    a = lay.obj_qpos[i]
    f["start_qpos"][a:a + 3] = [-40.0, -40.0, 0.5]  # far outside the rooms, in plain view
    recs = fc.check_episode("roomr", f)
    assert not _rec(recs, f"obj{i}", "start")["feasible"]
    assert _rec(recs, f"obj{i}", "start")["cells"] == 0
    goal = fc.check_episode("roomr", ds.episode_fields(arrays, r))
    assert _rec(recs, f"obj{i}", "goal") == _rec(goal, f"obj{i}", "goal")  # goal state untouched


def test_occluder_hides_an_object_unless_it_is_invisible(tiny):
    """A furniture box moved around the object hides it from cells in reach; the same box at
    alpha 0 (as parked slots are) does not."""
    arrays, _ = tiny
    r = _moved_row(arrays)
    i = int(np.flatnonzero(arrays["moved"][r])[0])
    f = _fields(arrays, r)
    c = _open_spot(f, i)
    _, lay = tp.template_model("roomr")
    g = int(next(b for b in lay.boxes if f["geom_rgba"][b, 3] > 0))
    f["geom_pos"][g] = c
    f["geom_size"][g] = np.linalg.norm(f["obj_half"][i]) + 0.05
    f["geom_quat"][g] = [1, 0, 0, 0]
    rec = _rec(fc.check_episode("roomr", f), f"obj{i}", "start")
    assert not rec["feasible"] and rec["cells"] > 0
    f["geom_rgba"][g, 3] = 0.0
    assert _rec(fc.check_episode("roomr", f), f"obj{i}", "start")["feasible"]


def test_no_reachable_cell_sees_nothing(tiny):
    arrays, _ = tiny
    for r in range(N):
        f = _fields(arrays, r)
        f["reachable"][:] = False
        recs = fc.check_episode("roomr", f)
        assert recs and not any(x["feasible"] for x in recs)


def test_command_writes_the_record(tiny, tmp_path, capsys):
    arrays, manifest = tiny
    data = tmp_path / "data"
    write_dataset(str(data), arrays, manifest)
    out = tmp_path / "feas.json"
    base = ["--dataset", "roomr", "--split", "val", "--data", str(data), "--quiet"]
    assert fc.main(base + ["--episodes", str(N), "--stride", "1", "--json", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert rec["episodes_checked"] == N and rec["rows"] == [0, N - 1]
    assert rec["changed_objects"] == {"moved": int(arrays["moved"].sum()),
                                      "openables": int(arrays["open_changed"].sum())}
    n_bad = rec["infeasible_at_start"]["total"] + rec["infeasible_at_goal"]["moved"]
    assert len(rec["infeasible"]) == n_bad
    assert "episodes (stride 1)" in capsys.readouterr().out

    # the same episodes with an empty reachable mask: every change is infeasible
    empty = dict(arrays, reachable=np.zeros_like(arrays["reachable"]))
    write_dataset(str(data), empty, manifest)
    assert fc.main(base + ["--episodes", str(N), "--stride", "1", "--json", str(out)]) == 0
    rec = json.loads(out.read_text())
    moved = rec["changed_objects"]["moved"]
    assert rec["infeasible_at_start"]["moved"] == rec["infeasible_at_goal"]["moved"] == moved
    assert rec["infeasible_at_start"]["openables"] == rec["changed_objects"]["openables"]
    assert rec["episodes_with_infeasible"] == N
    assert {(x["episode_id"], x["slot"], x["which"]) for x in rec["infeasible"]} >= {
        (r, f"obj{i}", w) for r in range(N) for i in np.flatnonzero(arrays["moved"][r])
        for w in ("start", "goal")}


@pytest.mark.parametrize("argv", [["--stride", "0"], ["--dataset", "nope"],
                                  ["--episodes", "600", "--stride", "2"]])
def test_bad_input_is_one_sentence(argv, capsys):
    assert fc.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m eval.jobs.feasibility_check: ") and "\n" not in err
