"""Entities (DBSCAN + features + PointNet++) and their matching, against NumPy/scikit-learn."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.cluster import DBSCAN

from cavr_jax import changes, entities
from cavr_jax.entities import EntityConfig, extract_entities, match_entities
from cavr_jax.features import FeatureConfig, pixel_features
from cavr_jax.geometry import Intrinsics
from cavr_jax.pointnet2 import (
    encode_batch,
    init_encoder,
    resample_points,
)

from tiny_encoder import TINY  # noqa: E402
PARAMS = init_encoder(TINY, seed=0)
ECFG = EntityConfig(max_entities=4, encoder=TINY)
C = 256
_EXTRACT = jax.jit(extract_entities, static_argnums=5)
_MATCH = jax.jit(match_entities, static_argnums=(2, 3))
FCFG = FeatureConfig()
RED, BLUE, GREEN = (200, 30, 30), (40, 60, 210), (30, 190, 40)


_PF = jax.jit(pixel_features, static_argnums=1)
_COLOUR_FEAT = {}


def _colour_feat(colour):
    if colour not in _COLOUR_FEAT:
        img = np.broadcast_to(np.asarray(colour, np.uint8), (5, 5, 3))
        _COLOUR_FEAT[colour] = np.asarray(_PF(jnp.asarray(img), FCFG))[2, 2]
    return _COLOUR_FEAT[colour]


def blobs(rng, centres, colours, per=30, spread=0.05, capacity=C):
    """A part buffer with Gaussian blobs, each with its colour's feature plus noise."""
    xyz = np.zeros((capacity, 3), np.float32)
    feat = np.zeros((capacity, FCFG.dim), np.float32)
    sizes = [per] * len(centres) if isinstance(per, int) else per
    starts = np.concatenate([[0], np.cumsum(sizes)])
    for b, (c, col) in enumerate(zip(centres, colours)):
        sl, m = slice(starts[b], starts[b + 1]), sizes[b]
        xyz[sl] = np.asarray(c) + rng.normal(0, spread, (m, 3))
        feat[sl] = _colour_feat(col) + rng.uniform(0, 0.05, (m, FCFG.dim))
    valid = np.arange(capacity) < starts[-1]
    return xyz, feat, valid


def sklearn_labels(xyz, valid, eps, ms):
    out = np.full(len(xyz), -1)
    if valid.any():
        out[valid] = DBSCAN(eps=eps, min_samples=ms).fit(xyz[valid].astype(np.float64)).labels_
    return out


def largest_first(labels, k):
    """Reference renumbering: clusters by size, largest first, ties by label; K kept."""
    ids = [c for c in range(labels.max() + 1)]
    order = sorted(ids, key=lambda c: (-(labels == c).sum(), c))[:k]
    out = np.full_like(labels, -1)
    for rank, c in enumerate(order):
        out[labels == c] = rank
    return out, len(ids) - len(order)


def assert_finite(ent):
    for leaf in jax.tree.leaves(ent):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_entity_stats_match_reference(rng):
    centres = [(0, 0, 0.5), (1.0, 0, 0.5), (0, 1.0, 0.2), (1, 1, 1), (2, 2, 0.1)]
    # The first (lowest-label) blob is the smallest: it is the one dropped, not the last.
    xyz, feat, valid = blobs(rng, centres, [RED, BLUE, GREEN, RED, BLUE], per=[12, 30, 20, 40, 25])
    ent = _EXTRACT(xyz, feat, valid, 0.15, 4, ECFG, PARAMS)
    labels = sklearn_labels(xyz, valid, 0.15, 4)
    assert labels.max() + 1 == 5
    labels, dropped = largest_first(labels, 4)
    np.testing.assert_array_equal(np.asarray(ent.labels), labels)
    assert int(ent.dropped) == dropped == 1 and np.asarray(ent.valid).all()
    assert not (np.asarray(ent.labels)[:12] >= 0).any()  # the small first blob
    counts = np.asarray(ent.count)
    assert (np.diff(counts) <= 0).all()
    masks = labels[None, :] == np.arange(4)[:, None]
    pts, pv = jax.vmap(lambda m: resample_points(jnp.asarray(xyz), m, TINY.num_points))(masks)
    geo = np.asarray(encode_batch(PARAMS, TINY, pts, pv))
    for k in range(4):
        sel = masks[k]
        assert int(ent.count[k]) == sel.sum() and int(pv[k].sum()) == min(sel.sum(), 32)
        np.testing.assert_allclose(np.asarray(ent.centroid[k]), xyz[sel].mean(0), atol=1e-5)
        np.testing.assert_allclose(np.asarray(ent.vis[k]), feat[sel].mean(0), atol=1e-5)
        np.testing.assert_allclose(np.asarray(ent.geo[k]), geo[k], atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(geo[k]), 1.0, atol=1e-5)
    no_enc = _EXTRACT(xyz, feat, valid, 0.15, 4, EntityConfig(4, TINY, use_encoder=False), None)
    assert not np.asarray(no_enc.geo).any() and no_enc.geo.shape == (4, TINY.embed_dim)
    np.testing.assert_array_equal(np.asarray(no_enc.vis), np.asarray(ent.vis))


@pytest.mark.parametrize("case", ["empty", "noise", "single_point"])
def test_degenerate_parts(case, rng):
    xyz = rng.uniform(-3, 3, (C, 3)).astype(np.float32)
    feat = rng.uniform(0, 1, (C, FCFG.dim)).astype(np.float32)
    valid = {
        "empty": np.zeros(C, bool),
        "noise": np.arange(C) < 40,
        "single_point": np.arange(C) < 1,
    }[case]
    ent = _EXTRACT(xyz, feat, valid, 0.05, 3, ECFG, PARAMS)
    assert_finite(ent)
    assert not np.asarray(ent.valid).any() and int(ent.dropped) == 0
    assert not np.asarray(ent.geo).any() and not np.asarray(ent.centroid).any()
    for method in ("hungarian", "sinkhorn", "auction"):
        r2c = np.asarray(_MATCH(ent, ent, "both", method))
        assert (r2c == -1).all()


def test_one_sided_changes_leave_rows_unmatched(rng):
    xyz, feat, valid = blobs(rng, [(0, 0, 0.5), (1, 0, 0.5)], [RED, BLUE])
    moved = _EXTRACT(xyz, feat, valid, 0.15, 4, ECFG, PARAMS)
    none = _EXTRACT(xyz, feat, np.zeros(C, bool), 0.15, 4, ECFG, PARAMS)
    assert int(moved.valid.sum()) == 2
    combos = [(m, "hungarian") for m in ("uniform", "geometric", "visual")]
    for mode, method in combos + [("both", "sinkhorn"), ("both", "auction")]:
        assert (np.asarray(_MATCH(moved, none, mode, method)) == -1).all()
        assert (np.asarray(_MATCH(none, moved, mode, method)) == -1).all()


def test_visual_matching_and_min_weight(rng):
    moved = _EXTRACT(*blobs(rng, [(0, 0, 0.5), (1, 0, 0.5)], [RED, BLUE]), 0.15, 4, ECFG, PARAMS)
    prot = _EXTRACT(*blobs(rng, [(0, 2, 0.5), (2, 2, 0.5)], [BLUE, RED]), 0.15, 4, ECFG, PARAMS)
    for method in ("hungarian", "sinkhorn", "auction"):
        np.testing.assert_array_equal(np.asarray(_MATCH(moved, prot, "visual", method))[:2], [1, 0])
    green = _EXTRACT(*blobs(rng, [(0, 2, 0.5), (2, 2, 0.5)], [GREEN, RED]), 0.15, 4, ECFG, PARAMS)
    np.testing.assert_array_equal(
        np.asarray(_MATCH(moved, green, "visual", "hungarian", 0.5)), [1, -1, -1, -1]
    )


def test_eps_sweep_and_rooms_vmap(rng):
    rooms = [
        blobs(rng, [(0, 0, 0.5), (0.5, 0, 0.5), (2, 0, 0)], [RED, BLUE, GREEN]),
        blobs(rng, [(0, 0, 0.5)], [RED]),
        (np.zeros((C, 3), np.float32), np.zeros((C, FCFG.dim), np.float32), np.zeros(C, bool)),
    ]
    xyz, feat, valid = (np.stack([r[i] for r in rooms]) for i in range(3))
    eps = np.asarray([0.005, 0.15, 0.8], np.float32)
    cfg = EntityConfig(4, TINY, use_encoder=False)
    f = jax.jit(
        jax.vmap(
            jax.vmap(
                lambda x, v, m, e: extract_entities(x, v, m, e, 4, cfg),
                in_axes=(None, None, None, 0),
            ),
            in_axes=(0, 0, 0, None),
        )
    )
    out = f(xyz, feat, valid, eps)
    for r in range(3):
        for e in range(3):
            labels, dropped = largest_first(sklearn_labels(xyz[r], valid[r], float(eps[e]), 4), 4)
            np.testing.assert_array_equal(np.asarray(out.labels[r, e]), labels)
            assert int(out.valid[r, e].sum()) == min(labels.max() + 1, 4)
            assert int(out.dropped[r, e]) == dropped
    assert [int(out.valid[0, e].sum()) for e in range(3)] == [0, 3, 2]


# ----------------------------------------------------- end to end through the diff-cloud
H = 64
INTR = Intrinsics(width=H, height=H)
POSE = np.array([0.0, 0.0, 1.5, 0.0, -math.radians(30)], np.float32)


def _render(boxes, h=H):
    """Floor z=0 and wall x=4 (grey, beige) plus shaded boxes, ray depth (CONVENTIONS)."""
    f_px = (h / 2) / np.tan(np.radians(45.0))
    jj, ii = np.meshgrid(np.arange(h) + 0.5 - h / 2, np.arange(h) + 0.5 - h / 2, indexing="xy")
    d = np.stack([jj, -ii, np.full_like(jj, -f_px)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    p = float(POSE[4])
    fwd, right = np.array([np.cos(p), 0.0, np.sin(p)]), np.array([0.0, -1.0, 0.0])
    d = d @ np.stack([right, np.cross(right, fwd), -fwd], 1).T
    o = POSE[:3].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.minimum(np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf), (4.0 - o[0]) / d[..., 0])
        rgb = np.where((o[2] + t * d[..., 2] < 1e-6)[..., None], 120.0, [210.0, 190, 150])
        for lo, hi, col in boxes:
            t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
            near = np.minimum(t1, t2)
            tn, tx = np.nanmax(near, -1), np.nanmin(np.maximum(t1, t2), -1)
            hit = (tn <= tx) & (tn > 0) & (tn < t)
            shade = np.array([1.0, 0.8, 0.65])[np.nanargmax(near, -1)]
            t = np.where(hit, tn, t)
            rgb = np.where(hit[..., None], np.asarray(col) * shade[..., None], rgb)
    return t.astype(np.float32), np.round(rgb).astype(np.uint8)


def _box(y0, col):
    return (np.array([1.6, y0, 0.0]), np.array([1.95, y0 + 0.35, 0.35]), col)


def test_two_objects_moved_end_to_end():
    """Red goes from y=-1.2 to y=+0.95, blue from y=-0.45 to y=+0.25: two moved and two
    protruding entities; the visual weight pairs red with red and blue with blue."""
    p_red, p_blue, q_red, q_blue = -1.2, -0.45, 0.95, 0.25
    wd, wrgb = _render([_box(p_red, RED), _box(p_blue, BLUE)])
    ud, urgb = _render([_box(q_red, RED), _box(q_blue, BLUE)])
    cfg = changes.DiffCloudConfig(capacity=C, feat_dim=FCFG.dim)
    cloud = jax.jit(changes.scan_diff_cloud, static_argnums=(8, 10, 11))(
        changes.empty_diff_cloud(cfg),
        wd[None],
        wrgb[None],
        POSE[None],
        ud[None],
        urgb[None],
        POSE[None],
        np.array([True]),
        INTR,
        0.1,
        cfg,
        FCFG,
    )
    assert int(cloud.moved.overflow) == int(cloud.protruding.overflow) == 0
    moved, prot = jax.jit(entities.cloud_entities, static_argnums=3)(cloud, 0.2, 3, ECFG, PARAMS)
    assert_finite((moved, prot))
    assert int(moved.valid.sum()) == 2 and int(prot.valid.sum()) == 2
    assert int(moved.dropped) == int(prot.dropped) == 0
    y_m, y_p = np.asarray(moved.centroid[:2, 1]), np.asarray(prot.centroid[:2, 1])
    for method in ("hungarian", "sinkhorn", "auction"):
        r2c = np.asarray(_MATCH(moved, prot, "visual", method))
        assert (r2c[2:] == -1).all()
        for i in range(2):
            src_red = abs(y_m[i] - (p_red + 0.175)) < 0.2
            dst_red = abs(y_p[r2c[i]] - (q_red + 0.175)) < 0.2
            assert src_red == dst_red
    r2c = np.asarray(_MATCH(moved, prot, "both", "hungarian"))
    assert sorted(r2c[:2].tolist()) == [0, 1]  # a full matching with the random-init encoder


def test_encoder_flag_requires_params():
    with pytest.raises(ValueError):
        extract_entities(jnp.zeros((8, 3)), jnp.zeros((8, 2)), jnp.zeros(8, bool), 0.1, 2, ECFG)
    with pytest.raises(ValueError):
        EntityConfig(max_entities=0)


def test_allowed_pairs_restrict_the_matching():
    """The category baseline's mask: a forbidden pair is never matched, even when it is the
    heaviest; the allowed ones are matched as without the mask."""
    k = ECFG.max_entities
    cent = jnp.zeros((k, 3))
    vis = jnp.eye(k, 8)
    ent = entities.Entities(centroid=cent, count=jnp.ones(k, jnp.int32), vis=vis,
                            geo=jnp.zeros((k, 4)), valid=jnp.arange(k) < 3,
                            dropped=jnp.int32(0), labels=jnp.full(4, -1, jnp.int32))
    free = match_entities(ent, ent, "visual")
    np.testing.assert_array_equal(np.asarray(free)[:3], [0, 1, 2])
    allowed = np.ones((k, k), bool)
    allowed[0, 0] = False  # 0 may not take its twin
    out = np.asarray(match_entities(ent, ent, "visual", allowed=jnp.asarray(allowed)))
    assert out[0] != 0
    assert all(allowed[r, c] for r, c in enumerate(out[:3]) if c >= 0)
    assert np.all(out[3:] == -1)
    none = np.asarray(match_entities(ent, ent, 3, allowed=jnp.zeros((k, k), bool)))
    assert np.all(none == -1)
