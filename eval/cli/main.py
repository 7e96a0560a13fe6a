"""The `cavr` console script: parses arguments and delegates; user mistakes get one sentence."""

from __future__ import annotations

import argparse
import os
import re
import sys

from eval.cli.args import Parser, UsageError, positive_int


def _add_dataset_args(p, episodes_default=None):
    p.add_argument("--dataset", default="roomr", help="task family: roomr or mrmir (default roomr)")
    p.add_argument("--split", default="test", help="train, val or test (default test)")
    p.add_argument("--episodes", type=positive_int("--episodes"), default=episodes_default,
                   help="first N episodes of the split (default: %(default)s; none = all)")
    p.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")


def _add_eval_args(e, out_default, agent=True):
    _add_dataset_args(e, episodes_default=8)
    if agent:
        e.add_argument("--agent", default="cavr", help="cavr (default), coverage, category, "
                       "oracle or null (RoomR's do-nothing baseline)")
    e.add_argument("--batch", type=positive_int("--batch"), default=8,
                   help="rooms per batch of the compiled episode program (default 8)")
    e.add_argument("--preset", default="quick", choices=("quick", "full"),
                   help="quick (default: 24x24 frames, short stages, minutes on a CPU) or "
                   "full (32x32, RoomR budgets: 300-step walkthrough and unshuffle)")
    e.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="agent parameter (epsilon_d, change_threshold, dbscan_eps, "
                   "dbscan_min_samples, min_weight, label_noise, match_weights) or episode "
                   "setting (e.g. resolution=32)")
    e.add_argument("--encoder", default=None, help="encoder checkpoint (run folder or "
                   "checkpoint folder from train-encoder; default: the shipped one)")
    e.add_argument("--out", default=out_default, help="run folder (default %(default)s)")
    e.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    e.add_argument("--devices", type=positive_int("--devices"), default=None,
                   help="shard each batch's rooms over the first N local devices (default: "
                   "the most devices that divide --batch)")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="cavr", description="cavr-jax: batched two-phase room "
                                     "rearrangement (simulator, CAVR agent, evaluation).")
    sub = parser.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="generate a dataset split into a folder")
    _add_dataset_args(g)
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--workers", type=positive_int("--workers"), default=None,
                   help="processes (default: all cores for large splits)")
    g.add_argument("--physics", default="c", help="settling engine: c (MuJoCo's mj_step per "
                   "configuration, default) or mjx (batched mjx.step, one program per scene)")

    s = sub.add_parser("dataset-stats", help="task-distribution statistics of a split")
    _add_dataset_args(s, episodes_default=None)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--data", default=None, help="read this dataset folder instead of generating")

    e = sub.add_parser("eval", help="evaluate an agent on a split (RoomR metrics)")
    _add_eval_args(e, "runs/eval")

    w = sub.add_parser("sweep", help="one traced agent parameter over several values, as one "
                       "vectorised program (sweep.csv, sweep.png)")
    w.add_argument("--param", required=True, help="epsilon_d, change_threshold, dbscan_eps, "
                   "dbscan_min_samples, min_weight, label_noise or match_weights")
    w.add_argument("--values", required=True, help="comma-separated values, e.g. 1,1.5,2,3")
    _add_eval_args(w, "runs/sweep")

    b = sub.add_parser("ablate", help="exploration x matching-weight ablation (the paper's "
                       "Table 3) on the same episodes; ablation.md")
    _add_eval_args(b, "runs/ablate", agent=False)

    sub.add_parser("bench", help="benchmarks: cavr bench {render,step,episode,sweep,encoder} "
                   "... --json F")
    sub.add_parser("merge", help="merge per-host run folders by episode id: cavr merge --out "
                   "DIR FOLDER ...")
    sub.add_parser("train-encoder", help="train the PointNet++ encoder: cavr train-encoder "
                   "--out DIR [--pairs N] [--epochs E] [--seed S]")
    v = sub.add_parser("visualize", help="figures and a video of one episode (walkthrough "
                       "map, diff-cloud, matched goals)")
    v.add_argument("--dataset", default="roomr", help="roomr or mrmir (default roomr)")
    v.add_argument("--split", default="test", help="train, val or test (default test)")
    v.add_argument("--episode", type=int, required=True, help="episode id within the split")
    v.add_argument("--agent", default="cavr", help="cavr (default), coverage, category or oracle")
    v.add_argument("--preset", default="quick", choices=("quick", "full"),
                   help="stage lengths and frame size, as in cavr eval (default quick)")
    v.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="agent parameter or episode setting, as in cavr eval")
    v.add_argument("--encoder", default=None, help="encoder checkpoint (default: shipped)")
    v.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    v.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    v.add_argument("--no-video", action="store_true", help="PNG figures only")
    v.add_argument("--out", required=True, help="output folder")

    r = sub.add_parser("render", help="render one episode's start view and write what checks it")
    r.add_argument("--dataset", default="roomr", help="roomr or mrmir (default roomr)")
    r.add_argument("--split", default="val", help="train, val or test (default val)")
    r.add_argument("--episode", type=int, required=True, help="episode id within the split")
    r.add_argument("--stage", default="walkthrough", help="walkthrough or unshuffle")
    r.add_argument("--resolution", type=int, default=128, help="image side in pixels (128)")
    r.add_argument("--fovy", type=float, default=90.0, help="vertical field of view, deg (90)")
    r.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    r.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    r.add_argument("--out", required=True, help="output folder")
    return parser


def enable_compile_cache() -> None:
    """JAX's persistent compilation cache under ``$CAVR_CACHE/jax``: a program compiled once
    on this machine (same shapes, config and JAX version) loads in seconds the next time.
    ``CAVR_JIT_CACHE=0`` turns it off; JAX's own ``JAX_COMPILATION_CACHE_DIR`` and
    ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``, where set, are left alone. Before JAX is
    imported this only sets those two variables (JAX reads them when it is imported), so
    commands that never compile (``--help``, ``merge``) do not pay for importing JAX."""
    if os.environ.get("CAVR_JIT_CACHE", "1") == "0":
        return
    from eval.jobs.files import cache_dir

    settings = {"jax_compilation_cache_dir": os.path.join(cache_dir(), "jax"),
                "jax_persistent_cache_min_compile_time_secs": 1.0}
    jax = sys.modules.get("jax")
    for name, value in settings.items():
        if os.environ.get(name.upper()):
            continue
        if jax is None:
            os.environ[name.upper()] = str(value)
        else:
            jax.config.update(name, value)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    enable_compile_cache()
    if argv[:1] == ["train-encoder"]:
        from train import train_encoder
        return train_encoder.main(argv[1:])
    if argv[:2] == ["bench", "encoder"]:
        from train import bench_encoder
        return bench_encoder.main(argv[2:])
    if argv[:1] == ["merge"]:
        from eval.scale import multihost
        return multihost.main(argv)
    if argv[:1] == ["bench"]:
        from eval.bench import main as bench
        try:
            return bench.main(argv[1:])
        except UsageError as err:
            print(f"cavr bench: {err}", file=sys.stderr)
            return 2
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as err:
        print(f"{getattr(err, 'prog', 'cavr')}: {err}", file=sys.stderr)
        return 2
    try:
        if args.command == "generate":
            from eval.jobs import commands
            return commands.generate(args)
        if args.command == "dataset-stats":
            from eval.jobs import commands
            return commands.dataset_stats(args)
        if args.command == "eval":
            from eval.scale import multihost
            multihost.initialize_from_env()  # before anything touches a JAX backend
            from eval.jobs import evaluate
            return evaluate.run(args)
        if args.command == "sweep":
            from eval.jobs import sweep
            return sweep.run(args)
        if args.command == "ablate":
            from eval.jobs import ablate
            return ablate.run(args)
        if args.command == "visualize":
            from eval.jobs import visualize
            return visualize.run(args)
        if args.command == "render":
            from eval.jobs import render as render_cmd
            return render_cmd.run(args)
    except (UsageError, ValueError, OSError) as err:
        from cavr_jax.encoder_io import EncoderCheckpointError
        from envs.dataset import DatasetError
        if not isinstance(err, (UsageError, DatasetError, EncoderCheckpointError, OSError)):
            raise
        msg = str(err) if not isinstance(err, OSError) else f"{err.strerror}: '{err.filename}'."
        print(f"cavr {args.command}: {msg}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
