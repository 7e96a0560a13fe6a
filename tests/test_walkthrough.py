"""Closer-aligned-retrace against the coverage baseline on generated roomr rooms."""

import jax
import numpy as np
from scipy import stats
from xla_helpers import xla_optimised

from envs import env as E
from eval import episode as EP


def test_car_sees_more_objects_close_than_coverage(roomr_small):
    arrays, _ = roomr_small
    # 25 walkthroughs: two scenes, different start poses (CAR won 18 rooms and lost 3 here;
    # over 50 rooms, 34 and 8)
    rows = list(range(0, 100, 4))
    tasks = E.tasks_from_dataset(arrays, rows)
    keys = jax.random.split(jax.random.PRNGKey(0), len(rows))
    seen = {}
    for agent in ("cavr", "coverage"):
        cfg = EP.EpisodeConfig(agent=agent, resolution=16, walk_steps=100)
        # 25 rooms x 101 steps: XLA's optimisations pay for themselves here (the suite turns
        # them off for its many tiny programs; over 50 rooms, 44 s instead of 163 s)
        with xla_optimised():
            out = EP.walkthrough_program(cfg)(EP.default_params(), tasks, keys)
        seen[agent] = np.asarray(out["objects_seen_close"])
        total = np.asarray(out["objects"])
        cov = np.asarray(out["coverage"])
        assert np.all((cov > 0) & (cov <= 1)) and cov.mean() > 0.3  # reachable floor seen
        assert np.all(np.isfinite(np.asarray(out["mean_min_distance"])))
        assert np.all(np.asarray(out["steps_walkthrough"]) <= 101)
    diff = seen["cavr"] - seen["coverage"]
    wins, losses = int((diff > 0).sum()), int((diff < 0).sum())
    print(f"seen within 1.5 m: CAR {seen['cavr'].sum() / total.sum():.3f}, coverage "
          f"{seen['coverage'].sum() / total.sum():.3f}; rooms won {wins}, lost {losses}")
    assert seen["cavr"].sum() > seen["coverage"].sum()
    # beyond noise: one-sided sign test over the rooms where the two differ
    assert stats.binomtest(wins, wins + losses, 0.5, alternative="greater").pvalue < 0.05


def test_epsilon_d_values_run_as_one_program(roomr_small):
    arrays, _ = roomr_small
    rows = [0, 60]
    tasks = E.tasks_from_dataset(arrays, rows)
    keys = jax.random.split(jax.random.PRNGKey(1), len(rows))
    cfg = EP.EpisodeConfig(agent="cavr", resolution=16, walk_steps=40)
    prog = jax.jit(jax.vmap(
        lambda eps: jax.vmap(lambda t, k: EP.run_walkthrough(
            cfg, EP.default_params()._replace(epsilon_d=eps), t, k))(tasks, keys)))
    out = prog(np.array([1.0, 1.5, 3.0], np.float32))
    steps = np.asarray(out["steps_walkthrough"])  # (3 values, 2 rooms)
    assert steps.shape == (3, 2)
    assert np.all(steps[2] <= steps[0])  # a looser threshold never walks longer
