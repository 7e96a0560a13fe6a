"""The benchmark commands run at tiny sizes (so they do not rot); no timing is asserted."""

import json
import subprocess
import sys


def _bench(tmp_path, *args):
    out = tmp_path / "b.json"
    r = subprocess.run([sys.executable, "-m", "eval.cli", "bench", *args, "--json", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def test_bench_render_and_step_write_json(tmp_path):
    rec = _bench(tmp_path, "render", "--batch", "2", "--resolution", "8", "--reps", "1")
    assert rec["fast_fps"] > 0 and rec["ref_fps"] > 0 and rec["ratio"] > 0
    assert rec["batch"] == 2 and rec["resolution"] == 8 and "device" in rec
    rec = _bench(tmp_path, "step", "--batch", "2", "--resolution", "8", "--reps", "1")
    assert rec["fast"]["room_steps_per_s"] > 0 and rec["ref"]["room_steps_per_s"] > 0


def test_bench_bad_input(tmp_path):
    r = subprocess.run([sys.executable, "-m", "eval.cli", "bench", "render", "--batch", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "must be positive" in r.stderr and "Traceback" not in r.stderr
