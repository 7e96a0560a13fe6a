"""Helpers shared by the tests that run the `cavr` CLI in a subprocess on tiny episodes."""

import csv
import subprocess
import sys

# Tiny stages and frames: the episode program compiles as usual but runs in seconds.
TINY = ["--set", "resolution=16", "--set", "walk_steps=30", "--set", "unshuffle_steps=30",
        "--set", "rearrange_steps=60", "--set", "settle_steps=20", "--set", "diff_capacity=512"]


def cli(*args):
    return subprocess.run([sys.executable, "-m", "eval.cli.main", *args], capture_output=True,
                          text=True)


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def one_sentence(r):
    """Exit code 2 with one line on stderr (MJX's optional-backend notices aside)."""
    lines = [x for x in r.stderr.splitlines() if x.strip() and "warp" not in x]
    return r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr
