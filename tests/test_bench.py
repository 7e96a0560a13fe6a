"""The benchmark commands run at tiny sizes (so they do not rot); no timing is asserted."""

import json
import subprocess
import sys


def _bench(tmp_path, *args):
    out = tmp_path / "b.json"
    r = subprocess.run([sys.executable, "-m", "eval.cli.main", "bench", *args, "--json", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def test_bench_render_and_step_write_json(tmp_path):
    rec = _bench(tmp_path, "render", "--batch", "2", "--resolution", "8", "--reps", "1")
    assert rec["fast_fps"] > 0 and rec["ref_fps"] > 0 and rec["ratio"] > 0
    assert rec["batch"] == 2 and rec["resolution"] == 8 and "device" in rec
    assert set(rec["fast"]) == {"1", "1+cap"} and len(rec["capacity"]) == 4
    rec = _bench(tmp_path, "render", "--batch", "2", "--resolution", "8", "--reps", "1",
                 "--chunks", "4", "--phases")
    assert set(rec["phases"]) == {"search", "render"} and rec["chunk"] == 4
    assert rec["phases"]["render"]["flops"] > rec["phases"]["search"]["flops"] > 0
    assert abs(rec["share"]["search"] + rec["share"]["shading"] - 1.0) < 1e-9
    rec = _bench(tmp_path, "step", "--batch", "2", "--resolution", "8", "--reps", "1",
                 "--parts")
    assert rec["fast"]["room_steps_per_s"] > 0 and rec["ref"]["room_steps_per_s"] > 0
    assert rec["fast_scan_rays"]["room_steps_per_s"] > 0
    assert rec["fast_pallas"]["room_steps_per_s"] > 0
    assert rec["fast_pallas_shade"]["room_steps_per_s"] > 0
    assert set(rec["parts"]) == {"render_s", "no_render_s", "nav_no_render_s"}
    assert all(v > 0 for v in rec["parts"].values())


def test_bench_bad_input(tmp_path):
    r = subprocess.run([sys.executable, "-m", "eval.cli.main", "bench", "render", "--batch", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "must be positive" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "eval.cli.main", "bench", "render", "--chunks", "0,x"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--chunks takes positive integers, none, pallas" in r.stderr
    assert "Traceback" not in r.stderr
