"""Ship a trained encoder: score it on the default test split and save it for ``cavr eval``.

    python -m train.ship_encoder --run DIR [--dest cavr_jax/checkpoints/default]
        [--test-pairs 7000] [--command "the training command"]

The default test split is the one a default ``cavr train-encoder`` run (77,000 pairs, seed
0) holds out: ``make_split("test", 7000, seed, views)`` with the run's seed and view settings,
7,000 pairs of instances drawn from the test seed, disjoint from every training split. The
encoder is saved with ``cavr_jax.encoder_io.save_encoder``; its ``encoder_metrics.json``
holds the run's metrics, the default-test metrics, the run's config and the command.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from cavr_jax.encoder_io import EncoderCheckpointError, load_encoder, save_encoder
from eval.cli.args import Parser, UsageError, int_at_least
from train.pairs import ViewConfig, make_split
from train.train_encoder import evaluate

DEFAULT_DEST = Path(__file__).resolve().parents[1] / "cavr_jax" / "checkpoints" / "default"
DEFAULT_TEST_PAIRS = 7000


def _views(data: dict) -> ViewConfig:
    return ViewConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def ship(run_dir, dest=DEFAULT_DEST, test_pairs: int = DEFAULT_TEST_PAIRS,
         command: str | None = None, progress: bool = True) -> dict:
    """Evaluates the run's encoder on the default test split and saves it into ``dest``.

    Returns:
      the metrics dict saved beside the checkpoint.
    """
    run_dir = Path(run_dir)
    config, params = load_encoder(run_dir)
    run_config = json.loads((run_dir / "config.json").read_text())
    run_metrics = json.loads((run_dir / "metrics.json").read_text())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=2 * test_pairs, desc="rendering test views", unit="view")
    split = make_split("test", test_pairs, run_config["seed"], _views(run_config["views"]),
                       progress=bar.update if bar else None)
    if bar is not None:
        bar.close()
    ev = evaluate(params, config, split)
    default_test = {
        "pairs": ev["pairs"], "seed": run_config["seed"], "auc": ev["auc"],
        "accuracy": ev["accuracy"], "threshold": ev["threshold"],
        "auc_same_family_negatives": ev["auc_same_family"],
        "auc_other_family_negatives": ev["auc_other_family"],
    }
    metrics = {"default_test": default_test, "run": run_metrics, "run_config": run_config,
               "command": command}
    steps = run_metrics["epochs_done"] * (run_config["train_pairs"] // run_config["batch_size"])
    save_encoder(dest, params, config, metrics=metrics, step=steps)
    return metrics


def main(argv: list[str] | None = None) -> int:
    """Returns 0 on success, 2 on a bad argument or an unusable run folder."""
    parser = Parser(prog="python -m train.ship_encoder", description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a finished train-encoder run folder")
    parser.add_argument("--dest", default=str(DEFAULT_DEST), help="encoder folder to write")
    parser.add_argument("--test-pairs", type=int_at_least("--test-pairs", 2),
                        default=DEFAULT_TEST_PAIRS)
    parser.add_argument("--command", default=None, help="the training command, recorded")
    try:
        args = parser.parse_args(argv)
        for name in ("config.json", "metrics.json"):
            if not (Path(args.run) / name).is_file():
                raise UsageError(f"--run {args.run} has no {name}; is it a train-encoder run?")
        metrics = ship(args.run, args.dest, args.test_pairs, args.command)
    except (UsageError, EncoderCheckpointError) as err:
        print(f"ship_encoder: {err}", file=sys.stderr)
        return 2
    except SystemExit as done:  # --help
        return int(done.code or 0)
    t = metrics["default_test"]
    print(f"{t['pairs']} default test pairs: accuracy {t['accuracy']:.4f} (best threshold), "
          f"ROC AUC {t['auc']:.4f}; wrote {args.dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
