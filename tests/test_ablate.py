"""`cavr ablate` and the mrmir episode program (tiny stages)."""

import json

from cli_helpers import TINY, cli, read_csv


def test_ablation_table_has_every_cell(tmp_path):
    out = tmp_path / "ablate"
    r = cli("ablate", "--episodes", "1", "--batch", "1", *TINY, "--out", str(out))
    assert r.returncode == 0, r.stderr
    md = (out / "ablation.md").read_text()
    body = [x for x in md.splitlines() if x.startswith("| closer") or x.startswith("| coverage")]
    assert len(body) == 8
    rows = read_csv(out / "episodes.csv")
    assert {(x["exploration"], x["match_weights"]) for x in rows} == {
        (e, w) for e in ("cavr", "coverage") for w in ("uniform", "visual", "geometric", "both")}


def test_mrmir_episode_runs_end_to_end(tmp_path):
    out = tmp_path / "mrmir"
    r = cli("eval", "--dataset", "mrmir", "--agent", "oracle", "--episodes", "1", "--batch",
             "1", *TINY, "--out", str(out))
    assert r.returncode == 0, r.stderr
    (row,) = read_csv(out / "episodes.csv")
    assert 0.0 <= float(row["success"]) <= 1.0
    assert float(row["end_energy"]) <= float(row["start_energy"]) + 1e-6
    assert json.loads((out / "config.json").read_text())["episode_config"]["family"] == "mrmir"
