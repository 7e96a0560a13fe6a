"""`cavr visualize`: the figures, the video and the metrics of one episode; bad input."""

import json
import subprocess
import sys

import numpy as np
from cli_helpers import TINY
from PIL import Image

from eval.jobs import visualize as V


def _visualize(*args):
    return subprocess.run([sys.executable, "-m", "eval.cli.main", "visualize", *args],
                          capture_output=True, text=True)


def test_added_at_slots_fill_in_order():
    # counts after each unshuffle step: 0, 2, 2, 5 -> slots 0-1 at step 1, 2-4 at step 3
    at = V.added_at([0, 2, 2, 5], capacity=7)
    assert at.tolist() == [1, 1, 3, 3, 3, 4, 4]  # slots 5, 6 never filled: len(counts)
    assert V.added_at([3, 3], capacity=4).tolist() == [0, 0, 0, 2]
    assert V.moments(np.arange(2, 11), (0.0, 0.5, 1.0)) == [2, 6, 10]
    assert V.frame_indices(900, 400).tolist() == list(range(0, 900, 3))
    assert len(V.frame_indices(50)) == 50


def test_room_bounds_skip_unused_rects():
    rects = np.array([[0, 0, 4, 3], [4, 1, 6, 2], [np.nan] * 4])
    assert V.room_bounds(rects, np.zeros((4, 4), bool), margin=0.5) == (-0.5, -0.5, 6.5, 3.5)


def test_visualize_one_episode(tmp_path):
    out = tmp_path / "vis"
    r = _visualize("--episode", "2", *TINY, "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert str(out) in r.stdout
    for name in ("walkthrough_map.png", "diff_cloud.png", "matched_goals.png"):
        with Image.open(out / name) as im:
            im.load()
            assert im.format == "PNG" and im.width >= 400 and im.height >= 200, (name, im.size)
    with Image.open(out / "episode.gif") as gif:
        assert gif.n_frames > 10 and gif.width > gif.height > 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= metrics["success"] <= 1.0 and metrics["steps_walkthrough"] > 0
    config = json.loads((out / "config.json").read_text())
    assert config["episode"] == 2 and config["episode_config"]["walk_steps"] == 30
    assert not list(out.glob("*.tmp"))


def test_bad_input_is_one_sentence(tmp_path):
    for args, needle in ((["--episode", "99999"], "--episode must be between 0 and 999"),
                         (["--episode", "0", "--set", "wibble=1"], "Unknown parameter 'wibble'")):
        r = _visualize(*args, "--out", str(tmp_path / "x"))
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr, r.stderr
        # (MuJoCo MJX's own "Failed to import warp" notices aside, where warp is missing)
        lines = [x for x in r.stderr.splitlines() if x and not x.startswith("Failed to import")]
        assert len(lines) == 1 and lines[0].startswith("cavr visualize: "), r.stderr
