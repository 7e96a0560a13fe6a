"""Sweep and ablate bad input, the overlay figure, the category baseline (tiny stages)."""

import jax
import jax.numpy as jnp
import numpy as np

from cli_helpers import cli_many, one_sentence


# `cavr sweep` and `cavr ablate` against `cavr eval` on the same episode are in
# tests/test_sharding.py, beside the 4-room evaluation they compare with.


def test_sweep_and_ablate_bad_input(tmp_path):
    out = str(tmp_path / "x")
    cases = [(["sweep", *args, "--out", out], needle) for args, needle in (
        (["--param", "speed", "--values", "1"], "Unknown parameter 'speed'"),
        (["--param", "epsilon_d", "--values", "1,far"], "needs a number"),
        (["--param", "epsilon_d", "--values", "1,1"], "twice"),
        (["--param", "epsilon_d", "--values", "-1"], "must be > 0"),
        (["--param", "match_weights", "--values", "both,shiny"], "one of"),
        (["--param", "epsilon_d", "--values", "1", "--agent", "null"], "null"))]
    cases += [(["ablate", "--set", "match_weights=visual", "--out", out], "conflicts"),
              (["ablate", "--exploration", "cavr,mass", "--out", out], "semantic"),
              (["eval", "--dataset", "mrmir", "--set", "resolution=0", "--out", out],
               "positive"),
              (["eval", "--agent", "semantic", "--semantic-model", str(tmp_path / "none"),
                "--out", out], "--semantic-model"),
              (["eval", "--set", "visual_feature=resnet", "--out", out], "learned")]
    for (argv, needle), r in zip(cases, cli_many(*(argv for argv, _ in cases))):
        assert one_sentence(r) and needle in r.stderr, (argv, r.stderr)


def test_category_labels_are_the_nearest_objects_family(roomr_small):
    from envs import env as E
    from envs import truth
    from eval import episode as EP

    arrays, _ = roomr_small
    cfg = EP.EpisodeConfig(agent="category")
    task = jax.tree.map(lambda x: x[0], E.tasks_from_dataset(arrays, [0]))
    centre, _ = truth.object_poses(cfg.layout(), task.goal_qpos)
    ok = np.asarray(task.fields["obj_valid"])
    fam = np.asarray(task.fields["obj_family"])
    far = jnp.full((2, 3), 100.0)
    cent = jnp.concatenate([centre[ok][:4] + 0.05, far])
    valid = jnp.ones(cent.shape[0], bool)
    key = jax.random.PRNGKey(0)
    lab = np.asarray(EP.category_labels(cfg, task, cent, valid, task.goal_qpos, 0.0, key))
    np.testing.assert_array_equal(lab[:4], fam[ok][:4])
    np.testing.assert_array_equal(lab[4:], [-1, -1])
    noisy = np.asarray(EP.category_labels(cfg, task, jnp.tile(cent[:1], (200, 1)),
                                          jnp.ones(200, bool), task.goal_qpos, 1.0, key))
    assert noisy.min() >= 0 and len(set(noisy.tolist())) > 10  # uniformly redrawn
    off = np.asarray(EP.category_labels(cfg, task, cent, jnp.zeros(cent.shape[0], bool),
                                        task.goal_qpos, 0.0, key))
    assert np.all(off == -1)


def test_overlay_draws_sweeps_of_one_parameter(tmp_path, capsys):
    from eval.jobs import overlay

    head = "depth_noise,episodes,success,success_ci68_low,success_ci68_high\n"
    for name, rows in (("a", ["0,4,0.5,0.4,0.6", "1,4,0.25,0.1,0.4"]),
                       ("b", ["0,4,0.75,0.6,0.9", "1,4,0.5,0.4,0.6"])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "sweep.csv").write_text(head + "\n".join(rows) + "\n")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "sweep.csv").write_text(head.replace("depth_noise", "move_noise")
                                              + "0,4,0.5,0.4,0.6\n")
    out = tmp_path / "fig.png"
    assert overlay.main(["--sweep", f"cavr={tmp_path / 'a'}", "--sweep", f"cov={tmp_path / 'b'}",
                         "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    capsys.readouterr()
    for argv, needle in ((["--sweep", f"x={tmp_path / 'a'}", "--sweep", f"y={tmp_path / 'c'}"],
                          "different parameters"),
                         (["--sweep", f"x={tmp_path / 'none'}"], "holds no sweep.csv"),
                         (["--sweep", str(tmp_path / "a")], "LABEL=FOLDER"),
                         (["--sweep", f"x={tmp_path / 'a'}", "--metric", "speed"], "speed")):
        assert overlay.main([*argv, "--out", str(tmp_path / "bad.png")]) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, err
    assert not (tmp_path / "bad.png").exists()
