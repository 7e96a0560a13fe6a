"""Per-pixel, category-agnostic visual features (the ``v`` of every diff-cloud point).

The paper takes ImageNet ResNet-18 features; pretrained weights cannot be downloaded here, so the
default extractor (``kind="hsv_hist"``) is a fixed colour descriptor: a soft HSV histogram over a
small square patch around each pixel, L2-normalised. Each pixel splits a unit mass in two:

- a *chromatic* mass ``c = s * clip(v / dark_value, 0, 1)`` (saturation, faded out in the dark,
  where hue is noise), spread over ``hue_bins x sat_bins`` bins by linear (triangular) soft
  binning, circular in hue;
- an *achromatic* mass ``1 - c`` spread over ``value_bins`` value (brightness) bins.

Hue and saturation do not change when a colour is shaded (scaled), so the chromatic part is
shading-invariant above ``dark_value``; greys, black and white differ by value. The patch sum
is a box filter with zero padding (edge pixels see fewer neighbours; the L2 norm removes the
count). Default dimension ``12 * 2 + 8 = 32``.

Other extractors (a learned Flax CNN) plug in through :func:`register_extractor` under a new
``kind``; :func:`pixel_features` dispatches on the static ``kind`` and passes ``params`` through.
Every function works on one frame; batch with ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from jax import Array, lax

__all__ = [
    "DEFAULT_FEATURES",
    "FeatureConfig",
    "FeatureExtractor",
    "batch_pixel_features",
    "feature_dim",
    "hsv_histogram",
    "pixel_features",
    "register_extractor",
    "rgb_to_hsv",
]


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Static configuration of the per-pixel feature extractor (hashable).

    Attributes:
      kind: which registered extractor (``"hsv_hist"`` built in).
      patch: odd side of the square patch the histogram is taken over (pixels).
      hue_bins: circular hue bins of the chromatic histogram.
      sat_bins: saturation bins of the chromatic histogram.
      value_bins: value bins of the achromatic histogram.
      dark_value: below this value (0..1) the chromatic mass fades linearly to 0.
    """

    kind: str = "hsv_hist"
    patch: int = 5
    hue_bins: int = 12
    sat_bins: int = 2
    value_bins: int = 8
    dark_value: float = 0.1

    def __post_init__(self):
        for name in ("patch", "hue_bins", "sat_bins", "value_bins"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}.")
        if self.patch % 2 != 1:
            raise ValueError(f"patch must be odd, got {self.patch}.")
        if not self.dark_value > 0:
            raise ValueError(f"dark_value must be > 0, got {self.dark_value!r}.")

    @property
    def dim(self) -> int:
        """Feature dimension F of this extractor."""
        return feature_dim(self)


DEFAULT_FEATURES = FeatureConfig()


class FeatureExtractor(Protocol):
    """What an extractor implements: one RGB frame to per-pixel features."""

    def __call__(self, cfg: FeatureConfig, rgb: Array, params: Any) -> Array:
        """Maps rgb (H, W, 3) uint8 (and optional params) to (H, W, F) float32."""
        ...


_REGISTRY: dict[str, tuple[FeatureExtractor, Callable[[FeatureConfig], int]]] = {}


def register_extractor(
    kind: str, extractor: FeatureExtractor, dim: Callable[[FeatureConfig], int]
) -> None:
    """Makes ``extractor`` available as ``FeatureConfig(kind=kind)``.

    Args:
      kind: the name (a new one; re-registering replaces).
      extractor: ``(cfg, rgb (H, W, 3) uint8, params) -> (H, W, F) float32``, pure JAX.
      dim: ``cfg -> F``.
    """
    _REGISTRY[kind] = (extractor, dim)


def _lookup(kind: str):
    if kind not in _REGISTRY:
        raise ValueError(f"unknown feature kind {kind!r}; registered: {', '.join(_REGISTRY)}")
    return _REGISTRY[kind]


def feature_dim(cfg: FeatureConfig) -> int:
    """Feature dimension F of ``cfg``'s extractor."""
    return int(_lookup(cfg.kind)[1](cfg))


def pixel_features(rgb: Array, cfg: FeatureConfig = DEFAULT_FEATURES, params: Any = None) -> Array:
    """Per-pixel visual features of one frame.

    Args:
      rgb: (H, W, 3) uint8 image.
      cfg: static extractor configuration.
      params: parameters of a learned extractor (unused by ``hsv_hist``).

    Returns:
      (H, W, F) float32, each pixel's vector L2-normalised (``hsv_hist``).
    """
    return _lookup(cfg.kind)[0](cfg, rgb, params)


def rgb_to_hsv(rgb: Array) -> Array:
    """HSV of an RGB image, all channels in [0, 1] (hue 0 for greys).

    Args:
      rgb: (..., 3) uint8 (or float in [0, 1]).

    Returns:
      (..., 3) float32 ``(h, s, v)``, h in [0, 1).
    """
    x = rgb.astype(jnp.float32)
    if jnp.issubdtype(rgb.dtype, jnp.integer):
        x = x / 255.0
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    v = jnp.max(x, axis=-1)
    c = v - jnp.min(x, axis=-1)
    s = jnp.where(v > 0, c / jnp.where(v > 0, v, 1.0), 0.0)
    safe = jnp.where(c > 0, c, 1.0)
    h = jnp.where(
        v == r, (g - b) / safe, jnp.where(v == g, 2.0 + (b - r) / safe, 4.0 + (r - g) / safe)
    )
    h = jnp.where(c > 0, jnp.mod(h / 6.0, 1.0), 0.0)
    return jnp.stack([h, s, v], axis=-1)


def _soft_linear(x: Array, bins: int) -> Array:
    """Linear soft binning of x in [0, 1] over bin centres (k + 0.5) / bins, clamped: (..., bins)."""
    if bins == 1:
        return jnp.ones(x.shape + (1,), jnp.float32)
    u = jnp.clip(x * bins - 0.5, 0.0, bins - 1.0)
    lo = jnp.minimum(jnp.floor(u), bins - 2.0)
    frac = u - lo
    k = jnp.arange(bins, dtype=jnp.float32)
    return jnp.where(k == lo[..., None], 1.0 - frac[..., None], 0.0) + jnp.where(
        k == lo[..., None] + 1.0, frac[..., None], 0.0
    )


def _soft_circular(h: Array, bins: int) -> Array:
    """Circular linear soft binning of h in [0, 1) over centres k / bins: (..., bins)."""
    u = h * bins
    lo = jnp.floor(u)
    frac = u - lo
    lo = jnp.mod(lo, bins)
    hi = jnp.mod(lo + 1.0, bins)
    k = jnp.arange(bins, dtype=jnp.float32)
    return jnp.where(k == lo[..., None], 1.0 - frac[..., None], 0.0) + jnp.where(
        k == hi[..., None], frac[..., None], 0.0
    )


def hsv_histogram(cfg: FeatureConfig, rgb: Array, params: Any = None) -> Array:
    """The built-in ``hsv_hist`` extractor (see the module docstring).

    Args:
      cfg: static configuration.
      rgb: (H, W, 3) uint8.
      params: unused.

    Returns:
      (H, W, hue_bins * sat_bins + value_bins) float32, L2-normalised per pixel.
    """
    del params
    hsv = rgb_to_hsv(rgb)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    chroma = s * jnp.clip(v / cfg.dark_value, 0.0, 1.0)
    hue_w = _soft_circular(h, cfg.hue_bins)
    sat_w = _soft_linear(s, cfg.sat_bins)
    chromatic = (chroma[..., None, None] * hue_w[..., :, None] * sat_w[..., None, :]).reshape(
        h.shape + (cfg.hue_bins * cfg.sat_bins,)
    )
    achromatic = (1.0 - chroma)[..., None] * _soft_linear(v, cfg.value_bins)
    per_pixel = jnp.concatenate([chromatic, achromatic], axis=-1)
    # the patch sum as two 1-D box sums (rows, then columns): 2p adds a pixel instead of p^2.
    # On the 2-core CPU the 5x5 sum was 87% of the extractor's time; the extractor is now 5.4x
    # faster. The sums differ from one 2-D window's by float rounding, about 1e-7.
    p = cfg.patch
    pooled = lax.reduce_window(per_pixel, 0.0, lax.add, (p, 1, 1), (1, 1, 1), "SAME")
    pooled = lax.reduce_window(pooled, 0.0, lax.add, (1, p, 1), (1, 1, 1), "SAME")
    norm = jnp.sqrt(jnp.sum(pooled * pooled, axis=-1, keepdims=True))
    return (pooled / jnp.maximum(norm, 1e-12)).astype(jnp.float32)


register_extractor(
    "hsv_hist", hsv_histogram, lambda cfg: cfg.hue_bins * cfg.sat_bins + cfg.value_bins
)


def batch_pixel_features(
    rgb: Array, cfg: FeatureConfig = DEFAULT_FEATURES, params: Any = None
) -> Array:
    """:func:`pixel_features` over a leading batch axis, rgb (B, H, W, 3) -> (B, H, W, F)."""
    return jax.vmap(lambda x: pixel_features(x, cfg, params))(rgb)
