import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def roomr_small():
    """A small generated roomr val set (two scenes), shared by the tests."""
    from envs import dataset as ds

    arrays, manifest = ds.generate("roomr", "val", episodes=100, seed=0, workers=1)
    return arrays, manifest


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(1234)
