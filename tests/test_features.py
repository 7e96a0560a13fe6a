"""Per-pixel HSV-histogram features against a plain NumPy/colorsys reference, and properties."""

import colorsys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cavr_jax import features
from cavr_jax.features import FeatureConfig, batch_pixel_features, pixel_features

CFG = FeatureConfig()
_PF = jax.jit(pixel_features, static_argnums=1)


def _lin_bins(x, bins):
    out = np.zeros(bins)
    if bins == 1:
        out[0] = 1.0
        return out
    centres = (np.arange(bins) + 0.5) / bins
    if x <= centres[0]:
        out[0] = 1.0
    elif x >= centres[-1]:
        out[-1] = 1.0
    else:
        k = int(np.searchsorted(centres, x, side="right") - 1)
        frac = (x - centres[k]) * bins
        out[k], out[k + 1] = 1.0 - frac, frac
    return out


def _circ_bins(h, bins):
    out = np.zeros(bins)
    u = h * bins
    k = int(np.floor(u))
    frac = u - k
    out[k % bins] += 1.0 - frac
    out[(k + 1) % bins] += frac
    return out


def reference(rgb, cfg=CFG):
    """Pixel by pixel: colorsys HSV, soft bins, patch sum with zero padding, L2 norm."""
    h_, w_, _ = rgb.shape
    dim = cfg.hue_bins * cfg.sat_bins + cfg.value_bins
    per = np.zeros((h_, w_, dim))
    for i in range(h_):
        for j in range(w_):
            h, s, v = colorsys.rgb_to_hsv(*(rgb[i, j].astype(np.float64) / 255.0))
            c = s * min(max(v / cfg.dark_value, 0.0), 1.0)
            chrom = np.outer(_circ_bins(h, cfg.hue_bins), _lin_bins(s, cfg.sat_bins)).ravel()
            per[i, j] = np.concatenate([c * chrom, (1 - c) * _lin_bins(v, cfg.value_bins)])
    r = cfg.patch // 2
    out = np.zeros_like(per)
    for i in range(h_):
        for j in range(w_):
            win = per[max(i - r, 0) : i + r + 1, max(j - r, 0) : j + r + 1]
            out[i, j] = win.sum((0, 1))
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


def _uniform(colour, size=8):
    return np.broadcast_to(np.asarray(colour, np.uint8), (size, size, 3)).copy()


def _cos(a, b):
    return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def test_dim_and_config():
    assert CFG.dim == features.feature_dim(CFG) == 32
    assert FeatureConfig(hue_bins=8, sat_bins=3, value_bins=4).dim == 28
    with pytest.raises(ValueError):
        FeatureConfig(patch=4)
    with pytest.raises(ValueError):
        pixel_features(jnp.zeros((4, 4, 3), jnp.uint8), FeatureConfig(kind="resnet18"))


@pytest.mark.parametrize("cfg", [CFG, FeatureConfig(patch=3, hue_bins=6, sat_bins=1)])
def test_matches_numpy_reference(cfg, rng):
    rgb = rng.integers(0, 256, (10, 11, 3)).astype(np.uint8)
    rgb[:3, :3] = 128  # greys (hue undefined)
    rgb[3, 3] = 0  # black
    rgb[4, 4] = (255, 0, 0)  # hue exactly 0
    rgb[5, 5] = (3, 0, 0)  # dark: chroma faded
    ours = np.asarray(_PF(jnp.asarray(rgb), cfg))
    np.testing.assert_allclose(ours, reference(rgb, cfg), atol=2e-5)


def test_same_colour_patch_same_feature():
    out = np.asarray(_PF(jnp.asarray(_uniform((200, 40, 90))), CFG))
    np.testing.assert_allclose(out, np.broadcast_to(out[4, 4], out.shape), atol=1e-6)


def test_different_hues_low_cosine_same_hue_shading_invariant():
    colours = [(220, 30, 30), (30, 200, 40), (40, 60, 220), (230, 220, 40)]
    feats = [np.asarray(_PF(jnp.asarray(_uniform(c)), CFG))[4, 4] for c in colours]
    for a in range(len(feats)):
        for b in range(a + 1, len(feats)):
            assert _cos(feats[a], feats[b]) < 0.1
    for c, f in zip(colours, feats):
        shaded = np.round(np.asarray(c) * 0.6).astype(np.uint8)
        g = np.asarray(_PF(jnp.asarray(_uniform(shaded)), CFG))[4, 4]
        assert _cos(f, g) > 0.95  # the achromatic share (1 - s) moves value bins


def test_greys_separate_by_value():
    greys = [(0, 0, 0), (128, 128, 128), (255, 255, 255)]
    feats = [np.asarray(_PF(jnp.asarray(_uniform(c)), CFG))[4, 4] for c in greys]
    assert _cos(feats[0], feats[1]) < 0.1 and _cos(feats[1], feats[2]) < 0.1
    assert _cos(feats[0], feats[2]) < 0.01


def test_batched_equals_single_and_register(rng):
    rgb = rng.integers(0, 256, (3, 6, 6, 3)).astype(np.uint8)
    batched = np.asarray(jax.jit(batch_pixel_features, static_argnums=1)(jnp.asarray(rgb), CFG))
    for b in range(3):
        np.testing.assert_allclose(batched[b], np.asarray(_PF(jnp.asarray(rgb[b]), CFG)), 1e-6)

    def grey(cfg, x, params):
        return jnp.mean(x.astype(jnp.float32), axis=-1, keepdims=True) * params

    features.register_extractor("test_grey", grey, lambda cfg: 1)
    out = pixel_features(jnp.asarray(rgb[0]), FeatureConfig(kind="test_grey"), 2.0)
    assert FeatureConfig(kind="test_grey").dim == 1 and out.shape == (6, 6, 1)
    np.testing.assert_allclose(np.asarray(out)[..., 0], rgb[0].mean(-1) * 2.0, rtol=1e-6)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1))
def test_unit_norm_nonnegative_finite(seed):
    rgb = np.random.default_rng(seed).integers(0, 256, (7, 7, 3)).astype(np.uint8)
    out = np.asarray(_PF(jnp.asarray(rgb), CFG))
    assert np.all(np.isfinite(out)) and np.all(out >= 0)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-5)
