"""Dataset files, statistics against the real RoomR episodes, and bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import cli_many

from envs import dataset as ds
from eval.jobs.datasets import write_dataset
from envs.stats import dataset_stats
from eval.jobs.roomr_reference import roomr_stats

ROOMR = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "roomr")


def _cavr(*args, env=None):
    return subprocess.run([sys.executable, "-m", "eval.cli.main", *args], capture_output=True,
                          text=True, env=env)


def test_write_load_round_trip_and_tamper_detection(tmp_path, roomr_small):
    arrays, manifest = roomr_small
    write_dataset(tmp_path / "d", arrays, manifest)
    a2, m2 = ds.load(str(tmp_path / "d"))
    assert m2["num_episodes"] == 100 and m2["generator_version"] == ds.GENERATOR_VERSION
    np.testing.assert_array_equal(a2["start_qpos"], arrays["start_qpos"])
    assert m2["rules"] == "roomr-2023" and m2["draws"]["kept"] == 100
    assert set(m2["draws"]) == {"kept", *m2["rejections"]}
    assert a2["rejected"].shape == (100, len(m2["rejections"]))
    assert a2["rejected"].sum() == sum(m2["draws"][k] for k in m2["rejections"])
    # a dataset made by an older generator, or for other rules, is refused in one sentence
    man = tmp_path / "d" / "manifest.json"
    good = man.read_text()
    for key, value in (("generator_version", "1.2"), ("rules", None)):
        m = json.loads(good)
        m.pop(key) if value is None else m.update({key: value})
        man.write_text(json.dumps(m))
        with pytest.raises(ds.DatasetError, match="regenerate it") as err:
            ds.load(str(tmp_path / "d"))
        assert str(err.value).count(". ") == 0 and "roomr-2023" in str(err.value)
        r = _cavr("dataset-stats", "--data", str(tmp_path / "d"))
        assert r.returncode == 2 and "regenerate it" in r.stderr and "Traceback" not in r.stderr
    man.write_text(good)
    npz = tmp_path / "d" / "episodes.npz"
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 2])
    with pytest.raises(ds.DatasetError, match="truncated or modified"):
        ds.load(str(tmp_path / "d"))
    (tmp_path / "d" / "manifest.json").write_text("{not json")
    with pytest.raises(ds.DatasetError, match="not a cavr dataset manifest"):
        ds.load(str(tmp_path / "d"))
    with pytest.raises(ds.DatasetError, match="does not exist"):
        ds.load(str(tmp_path / "nowhere"))


def test_bad_input_is_one_sentence(tmp_path):
    cases = (
        (["generate", "--dataset", "roomx", "--split", "val", "--out", "{tmp}"], "Unknown dataset"),
        (["generate", "--dataset", "roomr", "--split", "dev", "--out", "{tmp}"], "Unknown split"),
        (["generate", "--dataset", "roomr", "--episodes", "-3", "--out", "{tmp}"], "positive"),
        (["generate", "--dataset", "roomr", "--episodes", "5000", "--out", "{tmp}"], "between 1"),
        (["generate", "--dataset", "roomr", "--episodes", "2", "--out", "/proc/nope"], "cavr"),
        (["dataset-stats", "--data", "{tmp}/missing"], "does not exist"))
    argvs = [[a.replace("{tmp}", str(tmp_path / "out")) for a in args] for args, _ in cases]
    for (args, needle), r in zip(cases, cli_many(*argvs)):
        assert r.returncode != 0, args
        assert needle in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "out" / "episodes.npz").exists()


def test_generate_and_stats_cli(tmp_path):
    r = _cavr("generate", "--dataset", "roomr", "--split", "val", "--episodes", "2",
              "--out", str(tmp_path / "d"))
    assert r.returncode == 0, r.stderr
    r = _cavr("dataset-stats", "--data", str(tmp_path / "d"), "--json")
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout)
    for key in ("total_changes_hist", "moved_hist", "frac_openness_change",
                "openness_delta_mean", "displacement_median_m", "displacement_p10_m",
                "displacement_p90_m", "frac_disp_lt_0p5", "frac_disp_gt_3",
                "frac_height_change_gt_0p3", "frac_moved_with_same_family_twin",
                "pickupables_mean", "start_energy_mean", "area_m2_mean"):
        assert key in stats


# Tolerances for our generated roomr distribution against the real RoomR val file.
TOLERANCE = {
    "frac_openness_change": 0.12, "openness_delta_mean": 0.12, "displacement_median_m": 0.7,
    "frac_disp_lt_0p5": 0.12, "frac_disp_gt_3": 0.15, "frac_height_change_gt_0p3": 0.15,
    "frac_moved_with_same_family_twin": 0.12, "pickupables_mean": 3.0,
    "start_energy_mean": 0.6,
}


@pytest.mark.skipif(not os.path.exists(os.path.join(ROOMR, "val.json.gz")),
                    reason="shared/roomr is not beside this checkout")
def test_generated_distribution_matches_real_roomr(roomr_small):
    ours = dataset_stats(roomr_small[0], "roomr")
    real = roomr_stats(os.path.join(ROOMR, "val.json.gz"))
    train = roomr_stats(os.path.join(ROOMR, "train.json.gz"))
    for k in ("1", "2", "3", "4", "5"):
        assert abs(ours["total_changes_hist"][k] - real["total_changes_hist"][k]) < 0.05
    for k, tol in TOLERANCE.items():
        assert abs(ours[k] - real[k]) < tol, (k, ours[k], real[k])
        assert abs(ours[k] - train[k]) < tol + 0.05, (k, ours[k], train[k])
