"""`cavr bench episode` at a tiny size writes its record (no timing asserted), and refuses
device counts it cannot have in one sentence."""

import json
import os
import subprocess
import sys

import pytest
from cli_helpers import TINY


def _bench(env, *args):
    return subprocess.run([sys.executable, "-m", "eval.cli.main", "bench", "episode", *args],
                          capture_output=True, text=True, env=env)


def test_bench_episode_writes_record(tmp_path, env4):
    out = tmp_path / "e.json"
    # the null agent's program (no stages: it never acts) is enough for the record's shape;
    # the cavr agent's program is timed by the stages benchmark's test (test_sharding.py)
    r = _bench(env4, "--episodes", "4", "--batch", "4", "--devices", "1", "--reps", "1",
               "--agent", "null", *TINY, "--json", str(out))
    assert r.returncode == 0, r.stderr
    rec = json.loads(out.read_text())
    assert json.loads(r.stdout.strip().splitlines()[-1]) == rec  # printed and written
    for k in ("device", "jax", "batch", "resolution", "episodes", "reps", "config", "runs",
              "episodes_per_s", "compile_s", "peak_bytes", "bytes_per_room", "reference",
              "ratio", "targets"):
        assert k in rec, k
    assert rec["device"].startswith("cpu") and rec["batch"] == 4 and rec["resolution"] == 16
    run = rec["runs"]["1"]
    assert run["episodes_per_s"] > 0 and run["compile_s"] > 0 and len(run["times_s"]) == 1
    assert run["efficiency"] == pytest.approx(1.0) and rec["ratio"] == pytest.approx(1.0)
    assert run["peak_bytes"] is None  # the CPU keeps no allocator statistics
    assert run["compiled_bytes_per_room"] > 0 and run["rooms_per_device"] == 4
    assert rec["config"]["walk_steps"] == 30


def test_bench_episode_refuses_bad_device_counts(env4):
    r = _bench(env4, "--devices", "1,8")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--devices 8 exceeds the 4 local cpu devices." in r.stderr
    r = _bench(env4, "--devices", "4", "--batch", "6")
    assert r.returncode == 2 and "must be a multiple of the 4" in r.stderr


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _own_file(name: str) -> str | None:
    """The project's source file a record entry names, relative to the project (the record
    names files under the project by relative or absolute paths); None for the equations of
    JAX's transformations and of libraries."""
    if name.startswith(("(", "library:")):
        return None
    if os.path.isabs(name):
        if not name.startswith(ROOT + os.sep):
            return None
        name = os.path.relpath(name, ROOT)
    return name.replace(os.sep, "/")


def test_bench_compile_splits_the_compile_and_counts_equations(tmp_path, capsys, monkeypatch):
    import collections

    from eval.bench import compile as bench_compile
    from eval.cli.main import main

    tables = []  # the full (file, function) -> equations table the record's top is cut from

    def counting(closed_jaxpr):
        tables.append(counted(closed_jaxpr))
        return tables[-1]

    counted = bench_compile.equations_by_function
    monkeypatch.setattr(bench_compile, "equations_by_function", counting)
    # --stages-threads: its compiles are tested in test_sharding's stages test (where XLA's
    # cache holds them); here what the record makes of split_compile's result
    split_calls = []

    def split(cfg, params, models, tasks, keys, threads):
        split_calls.append((cfg, threads, tasks.start_qpos.shape[0]))
        return {"threads": threads, "total_s": 2.0}

    monkeypatch.setattr(bench_compile, "split_compile", split)
    out = tmp_path / "c.json"
    assert main(["bench", "compile", "--batch", "4", "--top", "5", *TINY,
                 "--stages-threads", "3", "--json", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == rec
    for k in ("trace_s", "lower_s", "compile_s"):
        assert rec[k] > 0
    assert abs(rec["total_s"] - rec["trace_s"] - rec["lower_s"] - rec["compile_s"]) < 1e-6
    assert rec["stablehlo_lines"] > 1000 and rec["jaxpr_equations"] > 1000
    # the full table: every equation counted once, under a positive count
    assert len(tables) == 1
    table = tables[0]
    total = rec["jaxpr_equations"]
    assert sum(table.values()) == total and min(table.values()) > 0 and len(table) > 5
    # the record's top: the table's five largest entries, largest first, shares of the total
    top = rec["top_functions"]
    assert len(top) == 5 and [t["equations"] for t in top] == sorted(
        (t["equations"] for t in top), reverse=True)
    assert top[-1]["equations"] >= sorted(table.values(), reverse=True)[5]
    for t in top:
        assert table[(t["file"], t["function"])] == t["equations"]
        assert t["share"] == pytest.approx(t["equations"] / total)
    assert sum(t["share"] for t in top) <= 1.0
    # settling physics is in the program (how many equations JAX's transformations make, and
    # so the order of the project's files, varies with its version: on a fresh jax 0.10.2
    # physics was not among the top five files, on an older one it was first)
    per_file = collections.Counter()
    for (f, _), n in table.items():
        per_file[_own_file(f)] += n
    assert per_file["envs/physics.py"] > 0 and per_file["cavr_jax/planning.py"] > 0
    assert sum(per_file.values()) == total
    [(cfg, threads, rooms)] = split_calls
    assert threads == 3 and rooms == 4 and cfg.resolution == 16 and cfg.walk_steps == 30
    assert rec["split"] == {"threads": 3, "total_s": 2.0,
                            "speedup": pytest.approx(rec["total_s"] / 2.0)}
    for flag in ("--top", "--stages-threads"):
        assert main(["bench", "compile", flag, "0"]) == 2
        assert capsys.readouterr().err.strip() == (f"cavr bench compile: {flag} must be a "
                                                   "positive integer, got 0.")

