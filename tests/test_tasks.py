"""Tasks: the RoomR shuffle schedule, budgets, settling and validity."""

import numpy as np

from envs import tasks, template


def test_change_schedule_is_uniform_over_1_to_5():
    totals = [sum(tasks.num_changes(i, True)) for i in range(50)]
    assert np.bincount(totals, minlength=6)[1:].tolist() == [10] * 5
    opens = [tasks.num_changes(i, True)[1] for i in range(50)]
    assert sum(opens) == 25
    assert all(tasks.num_changes(i, False)[1] == 0 for i in range(50))
    assert [sum(tasks.num_changes(i, False)) for i in range(0, 50, 10)] == [1, 2, 3, 4, 5]


def test_mrmir_change_counts_cycle_over_apartments():
    # one episode per apartment: the RoomR schedule runs over apartments, well mixed
    slots = [tasks.change_slot("mrmir", s, 0) for s in range(50)]
    assert sorted(slots) == list(range(50))
    totals = [sum(tasks.num_changes(k, True)) for k in slots]
    assert np.bincount(totals, minlength=6)[1:].tolist() == [10] * 5
    assert len(set(totals[:5])) >= 3
    assert [tasks.change_slot("roomr", 3, i) for i in range(50)] == list(range(50))


def test_generated_mrmir_episodes_follow_the_slot_schedule():
    from envs import dataset as ds

    a, _ = ds.generate("mrmir", "val", episodes=4, seed=0, workers=1)
    for e in range(4):
        k = tasks.change_slot("mrmir", int(a["scene_index"][e]), 0)
        n_move, n_open = tasks.num_changes(k, bool(a["open_valid"][e].any()))
        assert a["moved"][e].sum() == n_move and a["open_changed"][e].sum() == n_open


def test_budgets_follow_the_area_bins():
    assert tasks.budgets("roomr", 30.0) == (300, 50)
    assert [tasks.budgets("mrmir", a) for a in (5, 30, 100, 200, 400)] == [
        (50, 50), (200, 80), (300, 100), (500, 200), (800, 300)]


def test_generated_episodes_are_valid(roomr_small):
    arrays, _ = roomr_small
    _, lay = template.template_model("roomr")
    s = arrays["scene_index"]
    e_idx = arrays["episode_index"]
    moved = arrays["moved"].astype(bool)
    opened = arrays["open_changed"].astype(bool)
    for e in range(len(s)):
        n_move, n_open = tasks.num_changes(int(e_idx[e]), bool(arrays["open_valid"][s[e]].any()))
        assert moved[e].sum() == n_move and opened[e].sum() == n_open
        assert arrays["start_energy"][e] > 0
        valid = arrays["obj_valid"][s[e]].astype(bool)
        pos = arrays["start_qpos"][e][lay.obj_qpos[valid][:, None] + np.arange(3)]
        assert np.all(np.isfinite(pos)) and np.all(pos[:, 2] > -0.02)
        for k in np.flatnonzero(opened[e]):  # openness changes by more than 0.2
            qmax = arrays["open_qmax"][s[e]][k]
            q = lay.openable_qpos[k]
            delta = abs(arrays["start_qpos"][e][q] - arrays["goal_qpos"][s[e]][q]) / abs(qmax)
            assert delta > 0.2 + 1e-6
        ai, aj, h = arrays["agent_start"][e]
        assert 0 <= h < 4
