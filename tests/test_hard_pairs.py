"""The hard level's encoder pairs (`train.pairs.VIEW_LEVELS["hard"]`): look-alike negatives,
occluded views, and the comparison of checkpoints on each level's test pairs."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax.encoder_io import save_encoder
from cavr_jax.pointnet2 import init_encoder
from tests.tiny_encoder import TINY
from train import compare_encoders
from train.pairs import (
    VIEW_LEVELS,
    ViewConfig,
    level_views,
    make_split,
    occluder_mask,
    same_family_negative,
)


def test_same_family_share_pattern():
    k = np.arange(4000)
    # share 0.5 is the standard k % 4 pattern, so standard pairs are drawn as before
    np.testing.assert_array_equal(same_family_negative(4000, 0.5), k % 4 == 1)
    hard = same_family_negative(4000, VIEW_LEVELS["hard"].lookalike_share)
    assert not np.any(hard[k % 2 == 0])
    assert np.sum(hard) == 1500  # 3 of every 4 of the 2000 negatives
    np.testing.assert_array_equal(same_family_negative(4000, 1.0), k % 2 == 1)
    assert not np.any(same_family_negative(4000, 0.0))


def test_hard_split_negatives_are_mostly_lookalikes():
    views = level_views("hard", 32)
    views = ViewConfig(**{**views.__dict__, "grid": 24, "chunk": 80})
    split = make_split("test", 80, 1, views)
    fam = split.pool.family
    same = fam[split.inst_a] == fam[split.inst_b]
    neg = split.label == 0
    assert np.all(split.inst_a[neg] != split.inst_b[neg])
    assert np.sum(same & neg) == 30 and np.sum(neg) == 40
    assert np.all(split.valid_a.sum(1) > 0) and np.all(np.isfinite(split.points_a))


@pytest.mark.parametrize("seed", range(6))
def test_occluder_hides_the_hits_beyond_a_line(seed):
    rng = np.random.default_rng(seed)
    g = 16
    u = (np.arange(g) + 0.5) / g * 2 - 1
    uu, vv = (x.reshape(-1) for x in np.meshgrid(u, -u))
    hit = rng.uniform(size=g * g) < 0.6
    cfg = ViewConfig(occlusion_p=1.0, occlusion_max=0.9)
    hidden = np.asarray(occluder_mask(jax.random.PRNGKey(seed), jnp.asarray(hit),
                                      jnp.asarray(uu, jnp.float32),
                                      jnp.asarray(vv, jnp.float32), cfg))
    assert not np.any(hidden & ~hit)
    assert np.sum(hidden) <= 0.9 * np.sum(hit)
    if np.any(hidden):  # some direction puts every hidden hit beyond every kept one
        kept = hit & ~hidden
        ang = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
        proj = np.cos(ang)[:, None] * uu + np.sin(ang)[:, None] * vv
        sep = proj[:, hidden].min(1) >= proj[:, kept].max(1) - 1e-3
        assert np.any(sep)
    none = occluder_mask(jax.random.PRNGKey(seed), jnp.asarray(hit), jnp.asarray(uu),
                         jnp.asarray(vv), ViewConfig(occlusion_p=0.0, occlusion_max=0.9))
    assert not np.any(np.asarray(none))


def test_compare_encoders_scores_each_level(tmp_path, capsys):
    paths = []
    for s in (0, 1):
        path = tmp_path / f"enc{s}"
        save_encoder(path, init_encoder(TINY, s), TINY, metrics={}, step=0)
        paths.append(str(path))
    out = tmp_path / "cmp.json"
    argv = sum((["--encoder", p] for p in paths), []) + ["--test-pairs", "24", "--json",
                                                         str(out)]
    assert compare_encoders.main(argv) == 0
    records = json.loads(out.read_text())
    assert [(r["level"], r["encoder"]) for r in records] == [
        (lv, p) for lv in ("standard", "hard") for p in paths]
    for r in records:
        assert r["pairs"] == 24 and 0.0 <= r["auc"] <= 1.0
    printed = capsys.readouterr().out
    assert printed.count("\n") == 5 and "same-fam" in printed
    assert compare_encoders.main(["--encoder", paths[0], "--level", "easy"]) == 2
    assert "'easy'" in capsys.readouterr().err
    assert compare_encoders.main(["--encoder", str(tmp_path / "none")]) == 2
