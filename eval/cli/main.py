"""The `cavr` console script: one parser for every command, one dispatch; user mistakes get one
sentence.

`build_parser()` builds the whole tree (`eval.cli.bench_args` adds `cavr bench NAME`). Every
leaf names its handler, "module:function", which `main` imports only when the command runs
(`cavr --help` and `cavr merge` import no JAX) and calls with the parsed arguments; it returns
the exit status. Bad arguments, datasets, encoder checkpoints, training run folders and files
are printed as one sentence after the command's name, with exit status 2; anything else is a
bug and propagates."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from eval.cli.args import (Parser, UsageError, add_feasibility_args, agent_help, int_at_least,
                           positive_int)
from eval.cli.bench_args import ENCODER_BATCH, add_bench
from envs.levels import LEVELS

TRAIN_EPOCHS = 100  # train.train_encoder.DEFAULT_EPOCHS (tests/test_train.py checks they agree)
# train.train_visual_encoder's defaults (tests/test_visual_encoder.py checks they agree)
VISUAL_PAIRS, VISUAL_EPOCHS = 8800, 5


def _add_dataset_args(p, episodes_default=None):
    p.add_argument("--dataset", default="roomr", help="task family: roomr or mrmir (default roomr)")
    p.add_argument("--split", default="test", help="train, val or test (default test)")
    p.add_argument("--episodes", type=positive_int("--episodes"), default=episodes_default,
                   help="first N episodes of the split (default: %(default)s; none = all)")
    p.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    p.add_argument("--level", default="standard", choices=LEVELS,
                   help="generator level: standard (default) or hard (household palette, "
                   "look-alikes, clutter, objects in cupboards; docs/SIMULATOR.md)")


def _add_eval_args(e, out_default, agent=True):
    _add_dataset_args(e, episodes_default=8)
    if agent:
        e.add_argument("--agent", default="cavr", help=agent_help())
    e.add_argument("--batch", type=positive_int("--batch"), default=8,
                   help="rooms per batch of the compiled episode program (default 8)")
    e.add_argument("--preset", default="quick", choices=("quick", "full", "paper"),
                   help="quick (default: 24x24 frames, short stages, minutes on a CPU), "
                   "full (32x32, RoomR budgets: 300-step walkthrough and unshuffle) or paper "
                   "(RoomR's 224x224 frames and budgets; a GPU's work)")
    e.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="agent parameter (epsilon_d, change_threshold, dbscan_eps, "
                   "dbscan_min_samples, min_weight, label_noise, match_weights), sensor noise "
                   "(depth_noise, depth_dropout, rgb_noise, exposure_change, pose_drift, "
                   "heading_drift, move_noise; envs.sensors) or episode setting (e.g. "
                   "resolution=32)")
    e.add_argument("--encoder", default=None, help="encoder checkpoint (run folder or "
                   "checkpoint folder from train-encoder; default: the shipped one)")
    e.add_argument("--visual-encoder", default=None, help="visual encoder checkpoint for "
                   "--set visual_feature=learned (from train-visual-encoder; default: the "
                   "shipped one)")
    e.add_argument("--semantic-model", default=None, help="semantic search network for "
                   "--agent semantic (from train-semantic; default: the shipped one)")
    e.add_argument("--out", default=out_default, help="run folder (default %(default)s)")
    e.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    e.add_argument("--devices", type=positive_int("--devices"), default=None,
                   help="shard each batch's rooms over the first N local devices (default: "
                   "the most devices that divide --batch)")


def _leaf(parser, handler: str) -> None:
    """Marks `parser` as a command run by `handler` ("module:function", imported only when
    the command runs, so that building the parser imports no JAX)."""
    parser.set_defaults(handler=handler, prog=parser.prog)


def build_parser() -> argparse.ArgumentParser:
    """The whole `cavr` command tree; every leaf names its handler."""
    parser = Parser(prog="cavr", description="cavr-jax: batched two-phase room "
                                     "rearrangement (simulator, CAVR agent, evaluation).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    g = sub.add_parser("generate", help="generate a dataset split into a folder")
    _add_dataset_args(g)
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--workers", type=positive_int("--workers"), default=None,
                   help="processes (default: all cores for large splits)")
    g.add_argument("--physics", default="c", help="settling engine: c (MuJoCo's mj_step per "
                   "configuration, default) or mjx (batched mjx.step, one program per scene)")
    _leaf(g, "eval.jobs.commands:generate")

    s = sub.add_parser("dataset-stats", help="task-distribution statistics of a split")
    _add_dataset_args(s, episodes_default=None)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    _leaf(s, "eval.jobs.commands:dataset_stats")

    c = sub.add_parser("check-feasibility", help="independent check (MuJoCo's mj_ray from "
                       "every reachable cell within 1.5 m) that every change of a split can "
                       "be seen from where the agent can stand")
    add_feasibility_args(c)
    _leaf(c, "eval.jobs.feasibility_check:command")

    e = sub.add_parser("eval", help="evaluate an agent on a split (RoomR metrics)")
    _add_eval_args(e, "runs/eval")
    e.add_argument("--compile", default="auto", choices=("auto", "whole", "split"),
                   help="whole (one XLA program) or split (its five stages, compiled at the "
                   "same time: a shorter cold compile on a host with many cores, the same "
                   "results; one device); auto (default): split on a GPU host with 8 or "
                   "more cores and one device, whole otherwise")
    _leaf(e, "eval.jobs.evaluate:run")

    w = sub.add_parser("sweep", help="one traced agent parameter over several values, as one "
                       "vectorised program (sweep.csv, sweep.png)")
    w.add_argument("--param", required=True, help="epsilon_d, change_threshold, dbscan_eps, "
                   "dbscan_min_samples, min_weight, label_noise, match_weights or a sensor "
                   "noise (depth_noise, depth_dropout, rgb_noise, exposure_change, pose_drift, "
                   "heading_drift, move_noise)")
    w.add_argument("--values", required=True, help="comma-separated values, e.g. 1,1.5,2,3")
    _add_eval_args(w, "runs/sweep")
    _leaf(w, "eval.jobs.sweep:run")

    b = sub.add_parser("ablate", help="exploration x matching-weight ablation (the paper's "
                       "Table 3) on the same episodes; ablation.md")
    _add_eval_args(b, "runs/ablate", agent=False)
    b.add_argument("--exploration", default="cavr,coverage,semantic",
                   help="comma-separated walkthrough policies, rows of the table: cavr "
                   "(closer-aligned-retrace), coverage, semantic (default all three)")
    _leaf(b, "eval.jobs.ablate:run")

    v = sub.add_parser("visualize", help="figures and a video of one episode (walkthrough "
                       "map, diff-cloud, matched goals)")
    v.add_argument("--dataset", default="roomr", help="roomr or mrmir (default roomr)")
    v.add_argument("--split", default="test", help="train, val or test (default test)")
    v.add_argument("--episode", type=int, required=True, help="episode id within the split")
    v.add_argument("--agent", default="cavr", help=agent_help(exclude=("null",)))
    v.add_argument("--preset", default="quick", choices=("quick", "full", "paper"),
                   help="stage lengths and frame size, as in cavr eval (default quick)")
    v.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="agent parameter or episode setting, as in cavr eval")
    v.add_argument("--encoder", default=None, help="encoder checkpoint (default: shipped)")
    v.add_argument("--visual-encoder", default=None, help="visual encoder checkpoint for "
                   "--set visual_feature=learned (default: the shipped one)")
    v.add_argument("--semantic-model", default=None, help="semantic search network for "
                   "--agent semantic (default: the shipped one)")
    v.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    v.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    v.add_argument("--level", default="standard", choices=LEVELS, help="generator level "
                   "(default standard)")
    v.add_argument("--no-video", action="store_true", help="PNG figures only")
    v.add_argument("--out", required=True, help="output folder")
    _leaf(v, "eval.jobs.visualize:run")

    r = sub.add_parser("render", help="render one episode's start view and write what checks it")
    r.add_argument("--dataset", default="roomr", help="roomr or mrmir (default roomr)")
    r.add_argument("--split", default="val", help="train, val or test (default val)")
    r.add_argument("--episode", type=int, required=True, help="episode id within the split")
    r.add_argument("--stage", default="walkthrough", help="walkthrough or unshuffle")
    r.add_argument("--resolution", type=int, default=128, help="image side in pixels (128)")
    r.add_argument("--fovy", type=float, default=90.0, help="vertical field of view, deg (90)")
    r.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    r.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    r.add_argument("--level", default="standard", choices=LEVELS, help="generator level "
                   "(default standard)")
    r.add_argument("--out", required=True, help="output folder")
    _leaf(r, "eval.jobs.render:run")

    m = sub.add_parser("merge", help="merge per-host run folders by episode id (docs/SCALING.md)",
                       description="Merge per-host run folders' partial files by episode id "
                       "into --out; `cavr eval` with the same arguments on --out then only "
                       "assembles the results.")
    m.add_argument("--out", required=True, help="merged run folder")
    m.add_argument("folders", nargs="+", help="per-host run folders")
    m.add_argument("--name", default="batch", help="partial file prefix (default batch)")
    _leaf(m, "eval.scale.multihost:run")

    t = sub.add_parser("train-encoder", help="train the PointNet++ encoder on contrastive "
                       "partial-view pairs",
                       description="Train the PointNet++ geometric encoder on contrastive pairs.")
    t.add_argument("--out", required=True, help="run folder (resumes if it holds one)")
    t.add_argument("--pairs", type=int_at_least("--pairs", 100), default=77000,
                   help="pairs in all, train and test (default 77000)")
    t.add_argument("--epochs", type=int_at_least("--epochs", 1), default=TRAIN_EPOCHS,
                   help=f"epochs in all (default {TRAIN_EPOCHS})")
    t.add_argument("--seed", type=int_at_least("--seed", 0), default=0)
    t.add_argument("--batch-size", type=int_at_least("--batch-size", 1), default=ENCODER_BATCH,
                   help=f"pairs per step (default {ENCODER_BATCH})")
    t.add_argument("--encoder-config", default=None,
                   help="JSON of an EncoderConfig (default: the default network)")
    t.add_argument("--level", default="standard", choices=("standard", "hard"),
                   help="the generator level the pairs follow: hard = partly occluded views, "
                   "three negatives in four look-alikes (default standard)")
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    _leaf(t, "train.train_encoder:run")

    tv = sub.add_parser("train-visual-encoder", help="train the learned visual feature (a small "
                        "CNN) on contrastive rendered-view pairs",
                        description="Train the learned per-pixel visual feature "
                        "(--set visual_feature=learned) on contrastive rendered-view pairs; "
                        "reports its test AUC beside the HSV histogram's.")
    visual_encoder_args(tv)
    _leaf(tv, "train.train_visual_encoder:run")

    ts = sub.add_parser("train-semantic", help="train the semantic search prior (--agent "
                        "semantic) on walkthrough maps of the training rooms",
                        description="Train the semantic search prior (after MaSS) on maps "
                        "recorded along coverage walkthroughs of the train split.")
    ts.add_argument("--out", required=True, help="run folder")
    ts.add_argument("--dataset", default="roomr", help="task family: roomr or mrmir "
                    "(default roomr)")
    ts.add_argument("--level", default="standard", choices=LEVELS, help="generator level "
                    "(default standard)")
    ts.add_argument("--episodes", type=int_at_least("--episodes", 8), default=96,
                    help="training-split rooms walked (one in eight held out; default 96)")
    ts.add_argument("--preset", default="quick", choices=("quick", "full"),
                    help="walkthrough length and frame size (default quick)")
    ts.add_argument("--snapshots", type=int_at_least("--snapshots", 1), default=8,
                    help="maps kept per walkthrough, evenly spaced (default 8)")
    ts.add_argument("--epochs", type=int_at_least("--epochs", 1), default=30,
                    help="epochs (default 30)")
    ts.add_argument("--seed", type=int_at_least("--seed", 0), default=0)
    ts.add_argument("--data", default=None, help="a train-split dataset folder instead of "
                    "generating")
    ts.add_argument("--quiet", action="store_true", help="no progress bars")
    _leaf(ts, "train.train_semantic:run")

    add_bench(sub, _leaf)
    return parser


def visual_encoder_args(p) -> None:
    """train-visual-encoder's options (also `python -m train.train_visual_encoder`'s)."""
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--pairs", type=int_at_least("--pairs", 22), default=VISUAL_PAIRS,
                   help=f"pairs in all, train and test 10:1 (default {VISUAL_PAIRS})")
    p.add_argument("--epochs", type=int_at_least("--epochs", 1), default=VISUAL_EPOCHS,
                   help=f"epochs (default {VISUAL_EPOCHS})")
    p.add_argument("--seed", type=int_at_least("--seed", 0), default=0)
    p.add_argument("--batch-size", type=int_at_least("--batch-size", 1), default=64,
                   help="pairs per step (default 64)")
    p.add_argument("--resolution", type=int_at_least("--resolution", 8), default=32,
                   help="frame side in pixels (default 32)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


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


# Errors a command reports in one sentence (exit code 2), by module and class name: a module
# not imported yet cannot have raised its error, so none is imported here just to check.
_USER_ERRORS = (("envs.dataset", "DatasetError"),
                ("cavr_jax.encoder_io", "EncoderCheckpointError"),
                ("train.run_files", "RunError"))


def _user_message(err: BaseException) -> str | None:
    """The one sentence for a user's mistake, or None for a bug (which propagates)."""
    if isinstance(err, UsageError):
        return str(err)
    if isinstance(err, OSError):
        if err.filename is None:
            return f"{str(err.strerror or err).rstrip('.')}."
        return f"{err.strerror}: '{err.filename}'."
    for module, name in _USER_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None and isinstance(err, cls):
            return str(err)
    return None


def _handler(spec: str):
    module, _, function = spec.partition(":")
    return getattr(importlib.import_module(module), function)


def main(argv=None) -> int:
    """Runs one `cavr` command; returns its exit status (2, after one sentence on stderr, for
    a bad argument, dataset, encoder checkpoint, training run folder or file)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    enable_compile_cache()
    if os.environ.get("CAVR_DEVICE_LOCK"):  # runs take turns (eval.jobs.runner.take_device_turn)
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    try:
        args = build_parser().parse_args(argv)
    except UsageError as err:
        print(f"{getattr(err, 'prog', 'cavr')}: {err}", file=sys.stderr)
        return 2
    except SystemExit as done:  # --help
        return done.code if isinstance(done.code, int) else 0
    try:
        if args.command == "eval":
            from eval.scale import multihost
            multihost.initialize_from_env()  # before anything touches a JAX backend
        status = _handler(args.handler)(args)
    except (ValueError, OSError) as err:
        msg = _user_message(err)
        if msg is None:
            raise
        print(f"{args.prog}: {msg}", file=sys.stderr)
        return 2
    return 0 if status is None else int(status)


if __name__ == "__main__":
    sys.exit(main())
