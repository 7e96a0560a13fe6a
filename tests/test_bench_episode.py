"""`cavr bench episode` at a tiny size writes its record (no timing asserted), and refuses
device counts it cannot have in one sentence."""

import json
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
