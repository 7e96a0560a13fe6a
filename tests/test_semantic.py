"""The semantic search prior (cavr_jax.semantic), its walkthrough (exploration.semantic_step)
and its training (train.train_semantic), at tiny sizes."""

import fake_env as F
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cavr_jax import exploration as X
from cavr_jax import semantic as SM
from cavr_jax.mapping import MapState
from test_exploration import CFG, HW, N_ROOMS, stack

STEPS = 40  # walkthrough steps compared (a third of a fake room's walk)


def test_block_inputs_match_a_numpy_pooling(rng):
    n = CFG.map.shape
    mo = np.where(rng.random(n) < 0.4, rng.uniform(0.2, 9.0, n), np.inf).astype(np.float32)
    floor, obst = rng.random(n) < 0.3, rng.random(n) < 0.2
    got = np.asarray(SM.block_inputs(MapState(jnp.asarray(obst), jnp.asarray(floor),
                                              jnp.asarray(mo)), CFG))
    s, off = CFG.lattice.stride, CFG.lattice.offset
    lx, ly = CFG.lat_shape
    want = np.zeros((lx, ly, SM.INPUT_CHANNELS), np.float32)
    for a in range(lx):
        for b in range(ly):
            i0, j0 = off - s // 2 + a * s, off - s // 2 + b * s
            cells = [(i, j) for i in range(i0, i0 + s) for j in range(j0, j0 + s)
                     if 0 <= i < n[0] and 0 <= j < n[1]]
            m = min([mo[c] for c in cells], default=np.inf)
            want[a, b] = [np.isfinite(m), any(floor[c] for c in cells),
                          any(obst[c] for c in cells),
                          min(m, SM.MO_CLIP) / SM.MO_CLIP if np.isfinite(m) else 1.0,
                          sum(obst[c] for c in cells) / (s * s)]
    np.testing.assert_allclose(got, want, atol=1e-6)


def _object_prior(room, invert):
    """(Lx, Ly): 1 on the blocks of the room's small boxes (0 elsewhere), or the reverse."""
    lx, ly = CFG.lat_shape
    centre = (room.boxes[:, :2] + room.boxes[:, 3:5]) / 2
    ij = jnp.round((centre + 0.25) / 0.25).astype(jnp.int32)
    ij = jnp.where(room.small[:, None], ij, jnp.asarray([lx, ly]))
    hot = jnp.zeros((lx, ly), jnp.float32).at[ij[:, 0], ij[:, 1]].set(1.0, mode="drop")
    return jnp.where(invert, 1.0 - hot, hot)


def _semantic_walk(room, pose, key, invert):
    env, ag = F.reset(room, pose, HW), X.init_agent_state(CFG, key)
    prior = _object_prior(room, invert)
    params = X.ExploreParams(jnp.float32(1.5))

    def body(carry, _):
        env, ag = carry
        ag, a = X.semantic_step(ag, F.obs(env), params, CFG, lambda m: prior)
        return (F.step(room, env, a, HW), ag), a

    (env, ag), acts = jax.lax.scan(body, (env, ag), None, length=STEPS)
    return env.seen


@pytest.fixture(scope="module")
def walks():
    rng = np.random.default_rng(7)  # the rooms of tests/test_exploration.py
    made = [F.make_room(rng) for _ in range(N_ROOMS)]
    room, pose = stack([m[0] for m in made]), jnp.stack([jnp.asarray(m[1]) for m in made])
    keys = jax.random.split(jax.random.PRNGKey(0), N_ROOMS)
    inner = jax.vmap(_semantic_walk, (0, 0, 0, None))
    run = jax.jit(jax.vmap(inner, (None, None, None, 0)))
    seen = run(room, pose, keys, jnp.asarray([False, True]))
    return np.asarray(seen), np.asarray(room.small)


def test_the_prior_steers_the_walk(walks):
    """With the prior on the small boxes the walk sees more of them within 1.5 m in its first
    STEPS steps than with the prior on everything else, in the same rooms."""
    seen, small = walks
    frac = [(seen[k][small] <= 1.5).mean() for k in (0, 1)]
    per_room = [[(seen[k, i][small[i]] <= 1.5).mean() for i in range(N_ROOMS)] for k in (0, 1)]
    wins = sum(a > b for a, b in zip(*per_room))
    losses = sum(a < b for a, b in zip(*per_room))
    print(f"small boxes within 1.5 m after {STEPS} steps: prior on them {frac[0]:.3f}, "
          f"prior elsewhere {frac[1]:.3f}; rooms better {wins}, worse {losses}")
    assert frac[0] > frac[1] + 0.1 and wins > 2 * losses


def test_checkpoint_round_trip_and_errors(tmp_path):
    params = SM.init_semantic_model(SM.SemanticConfig(widths=(4, 4), dilations=(1, 2)), seed=3)
    SM.save_semantic_model(tmp_path / "m", params, metrics={"note": 1})
    back = SM.load_semantic_model(tmp_path / "m")
    assert back.config == params.config
    x = jax.random.uniform(jax.random.PRNGKey(1), (2, 9, 7, SM.INPUT_CHANNELS))
    np.testing.assert_array_equal(SM.object_logits(back, x), SM.object_logits(params, x))
    assert SM.param_count(back.config) == sum(v.size for v in jax.tree.leaves(back.weights))
    with pytest.raises(SM.SemanticCheckpointError, match="semantic"):
        SM.load_semantic_model(tmp_path / "nothing")
    (tmp_path / "m" / SM.CONFIG_FILE).write_text('{"widths": [4]}')
    with pytest.raises(SM.SemanticCheckpointError):
        SM.load_semantic_model(tmp_path / "m")


def test_object_blocks_and_room_mask(roomr_small):
    from envs import env as E
    from envs import truth
    from eval import episode as EP
    from train import train_semantic as TS

    arrays, _ = roomr_small
    cfg = EP.EpisodeConfig()
    task = jax.tree.map(lambda x: x[0], E.tasks_from_dataset(arrays, [0]))
    shape = cfg.explore().lat_shape
    obj, inside = np.asarray(TS.object_blocks(cfg, task, shape))
    centre = np.asarray(truth.object_poses(cfg.layout(), task.goal_qpos)[0])
    valid = np.asarray(task.fields["obj_valid"])
    want = {(int(round(x / 0.25)) + 1, int(round(y / 0.25)) + 1) for x, y in centre[valid, :2]}
    assert set(zip(*np.nonzero(obj))) == want
    assert (inside[obj > 0] > 0).all()  # every object lies in the room
    rects = np.asarray(task.fields["room_rects"])
    area = np.nansum((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1]))  # NaN: padding
    assert abs(inside.sum() * 0.0625 - area) < 0.25 * area


def test_train_semantic_rejects_bad_values(tmp_path, capsys):
    from eval.cli.main import main

    assert main(["train-semantic", "--out", str(tmp_path / "r"), "--episodes", "3"]) == 2
    err = capsys.readouterr().err
    assert "--episodes" in err and "at least 8" in err and "Traceback" not in err
    (tmp_path / "f").write_text("x")
    assert main(["train-semantic", "--out", str(tmp_path / "f"), "--quiet"]) == 2
    assert "not a folder" in capsys.readouterr().err
