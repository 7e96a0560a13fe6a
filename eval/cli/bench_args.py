"""The arguments of `cavr bench NAME` (pure argparse: building them imports no JAX).

Each benchmark is one sub-command whose handler (``module:function``, imported only when it
runs) takes the parsed arguments:

    render    eval.bench.main:run          frames/s of the fast path and the mjx.ray reference
    step      eval.bench.main:run          room-steps/s of the env step
    episode   eval.bench.episode:run       episodes/s of the episode program per device count
    sweep     eval.bench.episode:run       values x episodes/s of the sweep program
    compile   eval.bench.compile:run       trace / lower / compile seconds of the episode program
    stages    eval.bench.stages:run        seconds of each stage of the episode program apart
    matching  eval.bench.matching:run      the matching solvers against SciPy's exact optimum
    encoder   train.bench_encoder:run      encoder training pairs/s and embedding clouds/s
"""

from __future__ import annotations

from eval.cli.args import agent_help, int_at_least, positive_int

BENCHMARKS = ("render", "step", "episode", "sweep", "compile", "stages", "matching",
              "encoder")
ENCODER_BATCH = 64  # train.train_encoder.DEFAULT_BATCH (tests/test_train.py checks they agree)


def _frame_options(p) -> None:
    """The options `cavr bench render` and `cavr bench step` share."""
    p.add_argument("--batch", type=positive_int("--batch"), default=64)
    p.add_argument("--resolution", type=positive_int("--resolution"), default=64)
    p.add_argument("--reps", type=positive_int("--reps"), default=5)
    p.add_argument("--skip-ref", action="store_true", help="skip the mjx.ray reference")
    p.add_argument("--json", default=None, help="also write the record here")


def add_bench(sub, leaf) -> None:
    """Adds `bench` and its benchmarks to the top-level sub-parsers `sub`; `leaf(parser,
    handler)` marks a parser as a command run by `handler`."""
    bench = sub.add_parser("bench", help="benchmarks that print a JSON record (and write it "
                           "with --json F): " + ", ".join(BENCHMARKS),
                           description="Benchmarks: each prints its record and, with --json F, "
                           "writes it. None is a test.")
    b = bench.add_subparsers(dest="what", required=True, metavar="BENCHMARK")

    r = b.add_parser("render", help="frames/s of the fast path and the mjx.ray reference")
    _frame_options(r)
    r.add_argument("--chunks", default="1",
                   help="comma-separated fast-path chunk sizes (candidate geoms per scan step; "
                        "none = a whole type at once; pallas = the experimental one-kernel "
                        "search with tile culling, pallas-nocull without, pallas-t8 on 8x8 "
                        "tiles, pallas-shade search and shading in one kernel), each timed "
                        "with and without the scene's render capacity (the Pallas variants "
                        "with it only)")
    r.add_argument("--phases", action="store_true",
                   help="instead: time the nearest-hit search and the whole render apart "
                        "(first --chunks value, with the render capacity), with XLA's cost "
                        "analysis")
    leaf(r, "eval.bench.main:run")

    t = b.add_parser("step", help="room-steps/s of the env step, fast path and reference")
    _frame_options(t)
    t.add_argument("--parts", action="store_true",
                   help="also time the default step's parts apart: the observation's "
                        "render alone, the step without its render, and the "
                        "navigation-only step without its render")
    leaf(t, "eval.bench.main:run")

    e = b.add_parser("episode", help="episodes/s of the episode program per device count")
    _episode_options(e)
    leaf(e, "eval.bench.episode:run")
    s = b.add_parser("sweep", help="values x episodes/s of the sweep program")
    _episode_options(s)
    s.add_argument("--param", default="epsilon_d", help="traced parameter (default epsilon_d)")
    s.add_argument("--values", required=True, help="comma-separated values, e.g. 0.5,1,1.5")
    s.add_argument("--shard", default="rooms", choices=("rooms", "values"),
                   help="split the rooms (default) or the values over the devices")
    s.add_argument("--skip-ref", action="store_true",
                   help="skip the reference (the episode program once per value)")
    leaf(s, "eval.bench.episode:run")

    c = b.add_parser("compile", help="trace / lower / compile seconds of the episode program "
                     "and its size by source function")
    _program_options(c)
    c.add_argument("--top", type=positive_int("--top"), default=15,
                   help="source functions listed (default 15)")
    c.add_argument("--stages-threads", type=positive_int("--stages-threads"), default=None,
                   help="also compile the episode's five stages as separate programs, N XLA "
                        "compiles at a time, beside the whole program (what splitting the "
                        "program would save of a cold compile)")
    c.add_argument("--json", default=None, help="also write the record here")
    leaf(c, "eval.bench.compile:run")

    g = b.add_parser("stages", help="seconds of each stage of the episode program apart "
                     "(walkthrough, unshuffle, plan, rearrange, settling) beside the "
                     "environment alone and the whole program")
    g.add_argument("--episodes", type=positive_int("--episodes"), default=64,
                   help="episodes per repetition (64)")
    _program_options(g)
    g.add_argument("--reps", type=positive_int("--reps"), default=3,
                   help="timed repetitions (median; default 3)")
    g.add_argument("--skip-whole", action="store_true",
                   help="skip the whole program (its timing and the check that the stages "
                        "give its metrics)")
    g.add_argument("--json", default=None, help="also write the record here")
    leaf(g, "eval.bench.stages:run")

    m = b.add_parser("matching", help="the matching solvers (Hungarian, Sinkhorn, auction) "
                     "against SciPy's exact optimum on random problems")
    m.add_argument("--problems", type=positive_int("--problems"), default=500,
                   help="problems per configuration (default 500)")
    m.add_argument("--size", type=positive_int("--size"), nargs="+", default=[4, 8, 16],
                   help="sizes n: shapes n x n, n/2 x n and n x n/2 are run (default 4 8 16)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--tol", type=float, default=1e-5,
                   help="optimum if |total - scipy| <= tol (default 1e-5)")
    m.add_argument("--json", default=None, help="write the records here (atomically)")
    leaf(m, "eval.bench.matching:run")

    n = b.add_parser("encoder", help="encoder training pairs/s and embedding clouds/s")
    n.add_argument("--json", default=None, help="write the record to this path")
    n.add_argument("--batch", type=int_at_least("--batch", 1), default=ENCODER_BATCH,
                   help=f"pairs per training step (default {ENCODER_BATCH})")
    n.add_argument("--embed-batch", type=int_at_least("--embed-batch", 1), default=256,
                   help="clouds per embedding call (default 256)")
    n.add_argument("--reps", type=int_at_least("--reps", 1), default=5)
    n.add_argument("--tiny", action="store_true", help="a tiny network (smoke test)")
    leaf(n, "train.bench_encoder:run")


def _program_options(p) -> None:
    """The episode program's options (`eval.bench.episode.setup` reads them)."""
    p.add_argument("--batch", type=positive_int("--batch"), default=32,
                   help="rooms per program call (32)")
    p.add_argument("--preset", default="quick", choices=("quick", "full", "paper"))
    p.add_argument("--level", default="standard", choices=("standard", "hard"),
                   help="the generator's level (default standard)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--agent", default="cavr", help=agent_help())
    p.add_argument("--split", default="test")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    p.add_argument("--encoder", default=None, help="encoder checkpoint (default: shipped)")


def _episode_options(p) -> None:
    p.add_argument("--episodes", type=positive_int("--episodes"), default=64,
                   help="episodes per repetition (64)")
    _program_options(p)
    p.add_argument("--devices", default=None, help="comma-separated device counts (default: "
                   "1, 2, 4, ... up to the local device count)")
    p.add_argument("--partition", default="auto", choices=("auto", "shard_map"),
                   help="auto: jit with sharded inputs, as cavr eval runs it (default); "
                   "shard_map: each device runs its rooms alone (eval.sharding.per_device)")
    p.add_argument("--reps", type=positive_int("--reps"), default=3,
                   help="timed repetitions (median; default 3)")
    p.add_argument("--json", default=None, help="also write the record here")
