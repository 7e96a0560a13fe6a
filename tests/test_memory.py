"""The agent's bounded memory (kept walkthrough frames), its formula, and the check that a
setting fits before anything runs."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax.agent import walk_frames_bytes
from cavr_jax.geometry import Intrinsics, depth_to_world
from cavr_jax.navigation import ExploreConfig
from cli_helpers import cli, one_sentence
from eval import config as C
from eval import memory
from eval.errors import UsageError


@pytest.mark.parametrize("preset,over", [("quick", {}), ("paper", {}),
                                         ("quick", {"resolution": 48, "frame_stride": 3})])
def test_the_kept_frames_formula_is_the_agent_state(preset, over):
    cfg = C.episode_config("cavr", "roomr", preset, over)
    state = jax.eval_shape(cfg.make_agent().init, jax.ShapeDtypeStruct((2,), np.uint32))
    x = cfg.explore()
    k = cfg.frame_stride
    t = cfg.walk_steps + 1
    by_hand = t * (cfg.resolution // k) ** 2 * (4 + 3) + t * 5 * 4
    assert walk_frames_bytes(x) == memory.tree_bytes(state.frames) == by_hand
    if preset == "paper":  # 224x224 camera, 56x56 kept: 6.6 MB a room, not 106 MB
        assert (cfg.resolution, k) == (224, 4) and by_hand < 7e6


@pytest.mark.parametrize("k", [1, 3, 5])
def test_kept_pixels_back_project_as_the_camera_pixels_they_are(k):
    """For odd strides the kept frame with its intrinsics is exactly the camera's pixels."""
    intr = Intrinsics(30, 30)
    x = ExploreConfig(intr=intr, frame_stride=k)
    depth = jnp.asarray(np.random.default_rng(k).uniform(0.5, 4.0, (30, 30)), jnp.float32)
    pose = jnp.array([1.0, 2.0, 1.5, 0.7, -0.5], jnp.float32)
    full = depth_to_world(depth, pose, intr)
    kept = depth_to_world(x.keep_frame(depth), pose, x.kept_intr)
    np.testing.assert_allclose(np.asarray(kept), np.asarray(x.keep_frame(full)), atol=2e-5)


def test_settings_that_cannot_fit_are_refused_before_anything_runs(tmp_path):
    cfg = C.episode_config("cavr", "roomr", "quick", {"resolution": 100000})
    with pytest.raises(UsageError, match="resolution=100000 .* needs about .* TB a room"):
        memory.check_fits(cfg, 8)
    est = memory.check_fits(C.episode_config("cavr", "roomr", "quick", {}), 8)
    assert est["walk_frames"] < est["agent_state"] < est["total"]
    out = tmp_path / "run"
    r = cli("eval", "--set", "resolution=100000", "--out", str(out))
    assert one_sentence(r) and "resolution=100000" in r.stderr
    assert not os.path.exists(out)  # nothing claimed, generated or compiled
    r = cli("eval", "--set", "resolution=30", "--set", "frame_stride=4", "--out", str(out))
    assert one_sentence(r) and "multiple of frame_stride" in r.stderr


def test_stride_one_keeps_the_camera_frame_unchanged():
    x = ExploreConfig(intr=Intrinsics(24, 24))
    img = jnp.arange(24 * 24 * 3, dtype=jnp.float32).reshape(24, 24, 3)
    assert x.keep_frame(img) is img and x.kept_intr == x.intr
    y = dataclasses.replace(x, frame_stride=4)
    assert y.keep_frame(img).shape == (6, 6, 3) and y.kept_intr.width == 6
    assert float(y.keep_frame(img)[1, 2, 0]) == float(img[4 + 1, 8 + 1, 0])
