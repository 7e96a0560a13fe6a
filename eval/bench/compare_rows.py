"""Row-by-row comparison of run folders with earlier ones of the same episodes.

    python -m eval.bench.compare_rows NEW_ROOT OLD_ROOT

For each folder name under NEW_ROOT with an `episodes.csv` (or a sweep's `sweep_episodes.csv`)
that OLD_ROOT also has: the rows identical in every column, the rows whose success differs
(gained / lost), the walkthroughs whose step count differs, and the sums of success and of the
moved entities in each. Prints one line per folder. (Used by the GPU script after phase T1;
the repository's `docs/results/wave_h200` holds the earlier rows.)
"""

import csv
import pathlib
import sys


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def compare(new_dir, old_dir) -> str | None:
    for name in ("episodes.csv", "sweep_episodes.csv"):
        new, old = pathlib.Path(new_dir) / name, pathlib.Path(old_dir) / name
        if new.is_file() and old.is_file():
            break
    else:
        return None
    a, b = _rows(old), _rows(new)
    n = min(len(a), len(b))
    same = sum(a[i] == b[i] for i in range(n))
    gain = sum(float(b[i]["success"]) > float(a[i]["success"]) for i in range(n))
    lose = sum(float(b[i]["success"]) < float(a[i]["success"]) for i in range(n))
    walk = sum(a[i].get("steps_walkthrough") != b[i].get("steps_walkthrough") for i in range(n))

    def total(rows, key):
        return sum(float(r[key]) for r in rows[:n] if r.get(key) not in (None, ""))

    return (f"{pathlib.Path(new_dir).name}: {n} rows, {same} identical, success gained {gain} "
            f"lost {lose} (sum {total(a, 'success'):.0f} -> {total(b, 'success'):.0f}), "
            f"walkthroughs differing {walk}, moved entities "
            f"{total(a, 'entities_moved'):.0f} -> {total(b, 'entities_moved'):.0f}")


def main(argv) -> int:
    if len(argv) != 2:
        print("usage: python -m eval.bench.compare_rows NEW_ROOT OLD_ROOT", file=sys.stderr)
        return 2
    new_root, old_root = map(pathlib.Path, argv)
    for root in (new_root, old_root):
        if not root.is_dir():
            print(f"compare_rows: {root} is not a folder; give two folders of run folders.",
                  file=sys.stderr)
            return 2
    for d in sorted(p for p in new_root.iterdir() if p.is_dir()):
        line = compare(d, old_root / d.name)
        if line:
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
