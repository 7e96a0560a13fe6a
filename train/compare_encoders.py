"""Encoder checkpoints side by side on the test pairs of each generator level.

    python -m train.compare_encoders --encoder A [--encoder B ...] [--level standard,hard]
        [--test-pairs 7000] [--seed 0] [--json F]

Each level's test split is the one a ``cavr train-encoder --level L`` run of 77,000 pairs holds
out (``make_split("test", n, seed, level_views(L, num_points))``: instances drawn from the test
seed, disjoint from every training split). Every encoder is scored on the same pairs: ROC AUC
overall, against only the same-family (look-alike) negatives and against only the
other-family ones, and the accuracy at the best threshold. Prints a table; ``--json`` also
writes the records (temporary name, then rename).
"""

from __future__ import annotations

import json
import sys

from cavr_jax.atomic import write_atomic
from cavr_jax.encoder_io import EncoderCheckpointError, load_encoder
from eval.cli.args import Parser, UsageError, int_at_least
from train.pairs import VIEW_LEVELS, level_views, make_split
from train.train_encoder import evaluate

DEFAULT_TEST_PAIRS = 7000


def compare(encoders: list[str], levels: list[str], test_pairs: int = DEFAULT_TEST_PAIRS,
            seed: int = 0) -> list[dict]:
    """One record per (level, encoder): auc, auc_same_family_negatives,
    auc_other_family_negatives, accuracy, pairs."""
    loaded = [(path, *load_encoder(path)) for path in encoders]
    records, splits = [], {}
    for level in levels:
        for path, config, params in loaded:
            key = (level, config.num_points)
            if key not in splits:
                splits[key] = make_split("test", test_pairs, seed,
                                         level_views(level, config.num_points))
            ev = evaluate(params, config, splits[key])
            records.append({"level": level, "encoder": path, "pairs": ev["pairs"],
                            "seed": seed, "auc": ev["auc"],
                            "auc_same_family_negatives": ev["auc_same_family"],
                            "auc_other_family_negatives": ev["auc_other_family"],
                            "accuracy": ev["accuracy"]})
    return records


def main(argv: list[str] | None = None) -> int:
    """Returns 0 on success, 2 on a bad argument or an unreadable checkpoint."""
    parser = Parser(prog="python -m train.compare_encoders",
                    description=__doc__.splitlines()[0])
    parser.add_argument("--encoder", action="append", required=True,
                        help="an encoder checkpoint folder (repeat for several)")
    parser.add_argument("--level", default="standard,hard",
                        help="comma-separated generator levels (default standard,hard)")
    parser.add_argument("--test-pairs", type=int_at_least("--test-pairs", 2),
                        default=DEFAULT_TEST_PAIRS)
    parser.add_argument("--seed", type=int_at_least("--seed", 0), default=0)
    parser.add_argument("--json", default=None, help="also write the records here")
    try:
        args = parser.parse_args(argv)
        levels = [x.strip() for x in args.level.split(",") if x.strip()]
        bad = [x for x in levels if x not in VIEW_LEVELS] or ([] if levels else [args.level])
        if bad:
            raise UsageError(f"--level '{bad[0]}' is not one of {', '.join(VIEW_LEVELS)}.")
        records = compare(args.encoder, levels, args.test_pairs, args.seed)
    except (UsageError, EncoderCheckpointError, OSError) as err:
        print(f"compare_encoders: {err}", file=sys.stderr)
        return 2
    except SystemExit as done:  # --help
        return int(done.code or 0)
    print(f"{'level':9} {'AUC':>6} {'same-fam':>8} {'other-fam':>9} {'acc':>6}  encoder")
    for r in records:
        print(f"{r['level']:9} {r['auc']:6.3f} {r['auc_same_family_negatives']:8.3f} "
              f"{r['auc_other_family_negatives']:9.3f} {r['accuracy']:6.3f}  {r['encoder']}")
    if args.json:
        write_atomic(args.json, lambda f: f.write(json.dumps(records, indent=2).encode()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
