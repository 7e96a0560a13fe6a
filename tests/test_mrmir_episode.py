"""The mrmir episode program end to end (tiny stages)."""

import json

from cli_helpers import TINY, cli, read_csv


def test_mrmir_episode_runs_end_to_end(tmp_path):
    out = tmp_path / "mrmir"
    r = cli("eval", "--dataset", "mrmir", "--agent", "oracle", "--episodes", "1", "--batch",
             "1", *TINY, "--out", str(out))
    assert r.returncode == 0, r.stderr
    (row,) = read_csv(out / "episodes.csv")
    assert 0.0 <= float(row["success"]) <= 1.0
    assert float(row["end_energy"]) <= float(row["start_energy"]) + 1e-6
    assert json.loads((out / "config.json").read_text())["episode_config"]["family"] == "mrmir"
