"""`python -m eval.bench.compare_rows`: earlier and later rows of the same episodes."""

from eval.bench.compare_rows import compare, main

HEADER = "episode_id,success,steps_walkthrough,entities_moved\n"


def _run(folder, rows):
    folder.mkdir(parents=True)
    (folder / "episodes.csv").write_text(HEADER + "".join(f"{r}\n" for r in rows))


def test_compare_counts_identical_gained_and_lost_rows(tmp_path, capsys):
    _run(tmp_path / "old" / "roomr_full_cavr", ["0,1.0,10,1", "1,0.0,12,2", "2,1.0,9,1"])
    _run(tmp_path / "new" / "roomr_full_cavr", ["0,1.0,10,1", "1,1.0,14,1", "2,0.0,9,3"])
    _run(tmp_path / "new" / "only_new", ["0,1.0,10,1"])
    line = compare(tmp_path / "new" / "roomr_full_cavr", tmp_path / "old" / "roomr_full_cavr")
    assert line == ("roomr_full_cavr: 3 rows, 1 identical, success gained 1 lost 1 (sum 2 -> 2), "
                    "walkthroughs differing 1, moved entities 4 -> 5")
    assert compare(tmp_path / "new" / "only_new", tmp_path / "old" / "only_new") is None
    assert main([str(tmp_path / "new"), str(tmp_path / "old")]) == 0
    assert capsys.readouterr().out == line + "\n"
    assert main([str(tmp_path / "new")]) == 2
    assert main([str(tmp_path / "missing"), str(tmp_path / "old")]) == 2
    assert "missing is not a folder" in capsys.readouterr().err
