"""Several sweeps of one parameter in one figure (e.g. each agent's Success against a noise
level), each with its 68% band, from the sweeps' `sweep.csv` files:

    python -m eval.jobs.overlay --sweep cavr=runs/noise-cavr --sweep coverage=runs/noise-cov \
        [--metric success] --out figure.png

Every sweep must be of the same parameter (the first column of its `sweep.csv`). Bad input
(a missing or foreign folder, a metric the files lack, another parameter) gets one sentence
and exit code 2; the figure is written to a temporary name and renamed.
"""

from __future__ import annotations

import csv
import os
import sys

from eval.cli.args import Parser, UsageError
from eval.jobs.files import write_bytes_atomic


def read_sweep(folder: str) -> tuple[str, list[dict]]:
    """(the swept parameter, the rows of `folder/sweep.csv`)."""
    path = os.path.join(folder, "sweep.csv")
    try:
        with open(path) as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            param = (reader.fieldnames or [""])[0]
    except OSError:
        raise UsageError(f"--sweep '{folder}' holds no sweep.csv (a `cavr sweep` run folder "
                         "is needed).") from None
    if not rows or param in ("", "episodes"):
        raise UsageError(f"'{path}' is not a cavr sweep table.")
    return param, rows


def figure(sweeps: list[tuple[str, list[dict]]], param: str, metric: str, title: str) -> bytes:
    """PNG bytes: `metric` against `param`, one line and 68% band per (label, rows)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for label, rows in sweeps:
        x = [float(r[param]) for r in rows]
        y = [float(r[metric]) for r in rows]
        lo = [float(r[f"{metric}_ci68_low"]) for r in rows]
        hi = [float(r[f"{metric}_ci68_high"]) for r in rows]
        ax.plot(x, y, marker="o", label=label)
        ax.fill_between(x, lo, hi, alpha=0.2)
    ax.set(xlabel=param, ylabel=metric.replace("_", " "), title=title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def main(argv=None) -> int:
    p = Parser(prog="python -m eval.jobs.overlay", description=__doc__.splitlines()[0])
    p.add_argument("--sweep", action="append", required=True, metavar="LABEL=FOLDER",
                   help="a `cavr sweep` run folder and its label (repeat)")
    p.add_argument("--metric", default="success", help="a column of sweep.csv (default success)")
    p.add_argument("--title", default="", help="the figure's title")
    p.add_argument("--out", required=True, help="the PNG to write")
    try:
        args = p.parse_args(argv)
        sweeps, params = [], set()
        for item in args.sweep:
            label, sep, folder = item.partition("=")
            if not sep or not label or not folder:
                raise UsageError(f"--sweep expects LABEL=FOLDER, got '{item}'.")
            param, rows = read_sweep(folder)
            if f"{args.metric}_ci68_low" not in rows[0]:
                raise UsageError(f"--metric {args.metric} is not a column of "
                                 f"'{folder}/sweep.csv'.")
            params.add(param)
            sweeps.append((label, rows))
        if len(params) != 1:
            raise UsageError(f"the sweeps are of different parameters ({', '.join(sorted(params))});"
                             " overlay sweeps of one parameter.")
        png = figure(sweeps, params.pop(), args.metric, args.title)
        write_bytes_atomic(args.out, png)
    except UsageError as err:
        print(f"python -m eval.jobs.overlay: {err}", file=sys.stderr)
        return 2
    except SystemExit as done:
        return int(done.code or 0)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
