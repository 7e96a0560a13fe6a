"""The whole episode program end to end on small roomr episodes (tiny stages for CI)."""


import jax
import numpy as np

from envs import env as E
from eval import episode as EP

TINY = dict(resolution=16, walk_steps=40, unshuffle_steps=40, rearrange_steps=120,
            diff_capacity=512, settle_steps=30, use_encoder=False)


def _run(arrays, rows, agent):
    cfg = EP.EpisodeConfig(agent=agent, **TINY)
    tasks = E.tasks_from_dataset(arrays, rows)
    keys = jax.random.split(jax.random.PRNGKey(0), len(rows))
    out = EP.episode_program(cfg)(EP.default_params(), tasks, None, keys)
    return {k: np.asarray(v) for k, v in out.items()}


def test_oracle_fixes_easy_episodes(roomr_small):
    arrays, _ = roomr_small
    # episodes 1, 3, 5, 7: one openness change each; 2: one moved object
    rows = [1, 2, 3, 5]
    out = _run(arrays, rows, "oracle")
    assert out["success"].mean() >= 0.75
    for k in ("success", "fixed_strict", "energy_remaining", "end_energy"):
        assert np.all(np.isfinite(out[k]))
    assert np.all(out["end_energy"] <= out["start_energy"] + 1e-6)
