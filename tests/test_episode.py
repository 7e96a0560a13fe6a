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


def _accounts(out):
    """Every goal the executor was given has one fate: done (placed by a snap, opened) or a
    failure cause."""
    from cavr_jax.executor import FAIL_KEYS

    fails = sum(out[k] for k in FAIL_KEYS)
    np.testing.assert_array_equal(out["goals"], out["placed"] + out["opened"] + fails)
    assert np.all(out["picked"] >= out["placed"])


def test_oracle_fixes_every_change(roomr_small):
    arrays, _ = roomr_small
    # episodes 1, 3, 5: one openness change each; 2: one moved object
    rows = [1, 2, 3, 5]
    out = _run(arrays, rows, "oracle")
    changes = arrays["moved"][rows].sum(1) + arrays["open_changed"][rows].sum(1)
    np.testing.assert_array_equal(out["goals"], changes)  # the true changes, each a goal
    np.testing.assert_array_equal(out["placed"] + out["opened"], changes)
    np.testing.assert_array_equal(out["success"], 1.0)
    _accounts(out)
    for k in ("success", "fixed_strict", "energy_remaining", "end_energy"):
        assert np.all(np.isfinite(out[k]))
    assert np.all(out["end_energy"] <= out["start_energy"] + 1e-6)
