"""`cavr ablate` and the mrmir episode program (tiny stages)."""

import csv
import json
import subprocess
import sys


TINY = ["--set", "resolution=16", "--set", "walk_steps=30", "--set", "unshuffle_steps=30",
        "--set", "rearrange_steps=60", "--set", "settle_steps=20", "--set", "diff_capacity=512"]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "eval.cli", *args], capture_output=True,
                          text=True)


def _csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _one_sentence(r):
    lines = [x for x in r.stderr.splitlines() if x.strip() and "warp" not in x]
    return r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr


def test_ablation_table_has_every_cell(tmp_path):
    out = tmp_path / "ablate"
    r = _cli("ablate", "--episodes", "1", "--batch", "1", *TINY, "--out", str(out))
    assert r.returncode == 0, r.stderr
    md = (out / "ablation.md").read_text()
    body = [x for x in md.splitlines() if x.startswith("| closer") or x.startswith("| coverage")]
    assert len(body) == 8
    rows = _csv(out / "episodes.csv")
    assert {(x["exploration"], x["match_weights"]) for x in rows} == {
        (e, w) for e in ("cavr", "coverage") for w in ("uniform", "visual", "geometric", "both")}


def test_mrmir_episode_runs_end_to_end(tmp_path):
    out = tmp_path / "mrmir"
    r = _cli("eval", "--dataset", "mrmir", "--agent", "oracle", "--episodes", "1", "--batch",
             "1", *TINY, "--out", str(out))
    assert r.returncode == 0, r.stderr
    (row,) = _csv(out / "episodes.csv")
    assert 0.0 <= float(row["success"]) <= 1.0
    assert float(row["end_energy"]) <= float(row["start_energy"]) + 1e-6
    assert json.loads((out / "config.json").read_text())["episode_config"]["family"] == "mrmir"
