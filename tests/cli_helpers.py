"""Helpers shared by the tests that run the `cavr` CLI in a subprocess on tiny episodes."""

import csv
import subprocess
import sys

# XLA passes the suite's programs skip (tests/conftest.py; docs/PERFORMANCE.md#compile): the
# three while-loop passes of XLA's simplification fixed point.
SKIPPED_XLA_PASSES = ("--xla_disable_hlo_passes=while-loop-invariant-code-motion,"
                      "simplify-while-loops,while-loop-constant-sinking")
# The suite's XLA_FLAGS: those passes skipped, and XLA's CPU fusion emitters (its newer,
# MLIR-based code generator) off. The older emitters compile the tiny episode program in less
# time (XLA's compile 25.5 s against 30.4 s, and 21.4 against 31.3, one process after
# another) and give its rows to the byte (docs/PERFORMANCE.md#cpu-2-cores).
SUITE_XLA_FLAGS = SKIPPED_XLA_PASSES + " --xla_cpu_use_fusion_emitters=false"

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


_MANY = r"""
import contextlib, io, json, sys, traceback
from eval.cli.main import main
out = []
for argv in json.loads(sys.argv[1]):
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        try:
            rc = main(argv)
        except SystemExit as done:
            rc = done.code if isinstance(done.code, int) else 1
        except BaseException:
            traceback.print_exc()
            rc = 1
    out.append([rc, o.getvalue(), e.getvalue()])
sys.__stdout__.write("\n@@CLI_MANY@@" + json.dumps(out))
"""


def cli_many(*argvs, env=None):
    """Several `cavr` commands, one after the other in one interpreter (one import of JAX,
    and a program traced and compiled by one command serves the next). Returns one
    CompletedProcess-like result (`returncode`, `stdout`, `stderr`) per command."""
    import json

    r = subprocess.run([sys.executable, "-c", _MANY, json.dumps([list(a) for a in argvs])],
                       capture_output=True, text=True, env=env)
    assert "@@CLI_MANY@@" in r.stdout, r.stderr[-3000:]
    return [subprocess.CompletedProcess(a, rc, out, err) for a, (rc, out, err) in
            zip(argvs, json.loads(r.stdout.split("@@CLI_MANY@@")[-1]))]
