"""Dataset generation with worker processes: same arrays as one process, JAX on the CPU only.

On a GPU machine every generation worker used to initialise JAX on the GPU and ask for most of
its memory (CUDA_ERROR_OUT_OF_MEMORY in each, BrokenProcessPool). The workers now get
`ds.WORKER_ENV` (JAX_PLATFORMS=cpu, no preallocation, no visible CUDA device) before they
import anything; this process's environment and JAX backend are left as they were.
"""

import os

import jax
import numpy as np
import pytest

from envs import dataset as ds

# The environment a GPU machine might have: the workers must not inherit it.
HOSTILE_ENV = {"XLA_PYTHON_CLIENT_PREALLOCATE": "true", "CUDA_VISIBLE_DEVICES": "0"}


@pytest.fixture
def hostile_env(monkeypatch):
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)  # jax would pick the GPU if it had one
    for k, v in HOSTILE_ENV.items():
        monkeypatch.setenv(k, v)
    backend = jax.default_backend()
    yield
    # the parent's own environment and JAX backend are untouched
    assert "JAX_PLATFORMS" not in os.environ
    assert {k: os.environ.get(k) for k in HOSTILE_ENV} == HOSTILE_ENV
    assert jax.default_backend() == backend


def test_workers_run_jax_on_the_cpu_only(hostile_env):
    reports = list(ds.map_cpu_workers(ds.worker_report, range(2), workers=2))
    assert len(reports) == 2
    for r in reports:
        assert r["pid"] != os.getpid()
        assert r["env"] == {"JAX_PLATFORMS": "cpu", "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
                            "CUDA_VISIBLE_DEVICES": ""}
        assert r["jax_platforms"] == "cpu"  # what jax read when the worker imported it
        assert r["backend"] == "cpu" and r["platforms"] == ["cpu"]


def test_two_workers_give_the_arrays_of_one(hostile_env, monkeypatch):
    # roomr has 50 episodes a scene: 51 episodes are the fewest that make two jobs, so the
    # fewest for which two processes are started (one per submitted job, up to `workers`)
    n = ds.EPISODES_PER_SCENE["roomr"] + 1
    calls = []
    pool_map = ds.map_cpu_workers

    def spy(fn, items, workers):
        items = list(items)
        calls.append((len(items), workers))
        return pool_map(fn, items, workers)

    monkeypatch.setattr(ds, "map_cpu_workers", spy)
    a2, m2 = ds.generate("roomr", "val", episodes=n, seed=3, workers=2)
    assert calls == [(2, 2)]  # the pool path, with two jobs for two workers
    a1, m1 = ds.generate("roomr", "val", episodes=n, seed=3, workers=1)
    assert calls == [(2, 2)]  # one worker: no pool
    assert m1 == m2 and m2["num_scenes"] == 2
    assert sorted(a1) == sorted(a2) == sorted(ds.SCENE_KEYS + ds.EPISODE_KEYS)
    for k in a1:
        assert a1[k].dtype == a2[k].dtype, k
        assert a1[k].shape == a2[k].shape, k
        # exact: room_rects pads with NaN, equal where both are NaN; and the same bytes
        assert np.array_equal(a1[k], a2[k], equal_nan=a1[k].dtype.kind == "f"), k
        assert a1[k].tobytes() == a2[k].tobytes(), k


def test_mjx_physics_keeps_to_one_process(monkeypatch):
    # mjx settling runs on the accelerator, in this process: no pool, even if asked for one
    class Ran(Exception):
        pass

    seen = []

    def work(args):
        seen.append(args)
        raise Ran

    monkeypatch.setattr(ds, "map_cpu_workers", lambda *a: pytest.fail("a pool was started"))
    monkeypatch.setattr(ds, "_work", work)
    with pytest.raises(Ran):
        ds.generate("roomr", "val", episodes=51, workers=2, physics="mjx")
    assert len(seen) == 1 and seen[0][-1] == "mjx"
