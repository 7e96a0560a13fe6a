"""`cavr generate` and `cavr dataset-stats`."""

from __future__ import annotations

import json
import time

from envs import dataset as ds
from envs.stats import dataset_stats as compute_stats
from eval.jobs.datasets import check_writable, generate_with_progress, get_dataset, \
    write_dataset


def generate(args) -> int:
    ds.check_request(args.dataset, args.split, args.episodes)
    check_writable(args.out)
    t0 = time.perf_counter()
    if args.physics not in ds.PHYSICS:
        raise ds.DatasetError(f"Unknown physics '{args.physics}'; known: "
                              f"{', '.join(ds.PHYSICS)}.")
    arrays, manifest = generate_with_progress(args.dataset, args.split, args.episodes, args.seed,
                                              workers=args.workers, physics=args.physics,
                                              level=args.level)
    write_dataset(args.out, arrays, manifest)
    print(f"wrote {manifest['num_episodes']} {args.dataset}/{args.split} episodes to {args.out} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def dataset_stats(args) -> int:
    episodes = args.episodes if args.episodes or args.data else 200
    arrays, manifest = get_dataset(args.dataset, args.split, episodes, args.seed, args.data,
                                   args.level)
    stats = compute_stats(arrays, manifest["family"], manifest["level"])
    stats["dataset"], stats["split"] = manifest["family"], manifest["split"]
    stats["level"] = manifest["level"]
    if args.json:
        print(json.dumps(stats, sort_keys=True))
    else:
        for k, v in stats.items():
            print(f"{k:36s} {v}")
    return 0
