import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One persistent XLA compilation cache for the session (the CLI tests run subprocesses that
# compile the same episode programs; a cache hit turns a minute of compiling into seconds).
# The process that makes it (pytest's main process; the xdist workers inherit the variable)
# removes it when it exits.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="cavr-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
    # eval.jobs.program_cache keeps the lowered programs beside it
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"] + "-programs",
                    ignore_errors=True)
# Tests run tiny episodes, where XLA's optimisation passes cost far more than they save: the
# tiny episode program compiles in about half the time and gives identical results.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# XLA's three while-loop passes run again in each of the ~19 rounds of its simplification
# fixed point: skipping them takes about 9% off the tiny episode program's compile, with the
# same outputs bitwise (docs/PERFORMANCE.md#compile). Appended to any XLA_FLAGS already set;
# `env4` keeps them; the main job's test drops them (it runs XLA's whole pipeline).
# XLA's CPU fusion emitters are off too (`cli_helpers.SUITE_XLA_FLAGS`).
from cli_helpers import SUITE_XLA_FLAGS  # noqa: E402

if "xla_disable_hlo_passes" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + SUITE_XLA_FLAGS).strip()

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def roomr_small(tmp_path_factory):
    """A small generated roomr val set (two scenes), shared by the tests: generated once a
    session, by the first pytest-xdist worker that needs it, which writes it as a dataset
    folder (`envs.dataset`'s own files) that the other worker loads."""
    import fcntl

    from envs import dataset as ds
    from eval.jobs.datasets import write_dataset

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # this session's folder, shared by its workers
    folder = root / "roomr_small"
    with open(root / "roomr_small.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not (folder / "manifest.json").exists():
            arrays, manifest = ds.generate("roomr", "val", episodes=100, seed=0, workers=1)
            write_dataset(folder, arrays, manifest)
            return arrays, manifest
    return ds.load(str(folder))


@pytest.fixture(scope="session")
def env4():
    """Environment of a `cavr` subprocess with 4 virtual CPU devices, sharing the session's
    compilation cache with every test that uses it (on both xdist workers)."""
    from eval.scale import multihost

    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count=4",
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    for k in multihost.ENV_VARS + (multihost.AUTO_VAR,):
        env.pop(k, None)
    return env


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(1234)


# The longest files first: pytest-xdist (--dist loadfile) hands out whole files in collection
# order, and a long file collected last leaves the other worker idle at the end.
SLOW_FILES = ("test_sharding.py", "test_walkthrough.py", "test_sweep.py", "test_mrmir_episode.py",
              "test_eval.py", "test_episode.py", "test_bench_episode.py", "test_visualize.py",
              "test_semantic.py", "test_bench.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FILES)))  # stable
