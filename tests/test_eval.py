"""`cavr eval`: the README's main job, the run folder, resuming, bad input."""

import csv
import json
import os
import re
import subprocess
import sys

import numpy as np
from cli_helpers import SUITE_XLA_FLAGS, cli_many


def _eval(*args, env=None):
    return subprocess.run([sys.executable, "-m", "eval.cli.main", "eval", *args],
                          capture_output=True, text=True, env=env)


def _csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_main_job_quick_default_solves_some_episodes(tmp_path):
    out = tmp_path / "run"
    # the README's `cavr eval`, with its quick default and XLA's optimisations on, as a user
    # runs it (the suite turns them off for its tiny programs, tests/conftest.py; here they
    # repay their compile: 8 quick episodes in 78 s instead of 88 s, the same rows)
    flags = os.environ.get("XLA_FLAGS", "").replace(SUITE_XLA_FLAGS, "").strip()
    r = _eval("--out", str(out), env=dict(os.environ, JAX_DISABLE_MOST_OPTIMIZATIONS="0",
                                          XLA_FLAGS=flags))
    assert r.returncode == 0, r.stderr
    rows = _csv(out / "episodes.csv")
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(rows) == 8 and metrics["eval/episodes"] == 8
    success = np.array([float(r["success"]) for r in rows])
    assert abs(metrics["unshuffle/success"]["mean"] - success.mean()) < 1e-9
    assert success.mean() > 0.2  # the CAVR agent fixes changes end to end
    assert json.loads((out / "config.json").read_text())["agent"] == "cavr"
    # the executor's failure table: every goal is done or has one cause
    from cavr_jax.executor import FAIL_KEYS

    goals = sum(float(r["goals"]) for r in rows)
    assert metrics["execution/goals"] == goals > 0
    assert metrics["execution/placed"] + metrics["execution/opened"] + sum(
        metrics[f"execution/{k}"] for k in FAIL_KEYS) == goals
    assert "executor:" in r.stdout
    # the rows of this command when the executor's per-goal outcomes came in (generator 2.0;
    # the file is that code's episodes.csv; the comparison allows for another CPU's rounding)
    expected = _csv(os.path.join(os.path.dirname(__file__), "data",
                                 "quick_default_episodes.csv"))
    assert [list(r) for r in rows] == [list(r) for r in expected]  # the columns, in order
    got = np.array([[float(v) for v in r.values()] for r in rows])
    want = np.array([[float(v) for v in r.values()] for r in expected])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_resume_and_config_mismatch(tmp_path):
    out = tmp_path / "null"
    args = ("eval", "--agent", "null", "--episodes", "12", "--batch", "4", "--out", str(out))
    assert cli_many(args)[0].returncode == 0
    first = (out / "episodes.csv").read_text()
    # a run killed after two of its three batches: the last batch and the results are gone
    os.remove(out / "partial" / "batch_00002.json")
    os.remove(out / "episodes.csv")
    os.remove(out / "metrics.json")
    r, bad = cli_many(args, ("eval", "--agent", "null", "--episodes", "6", "--batch", "4",
                             "--out", str(out)))
    assert r.returncode == 0, r.stderr
    assert (out / "episodes.csv").read_text() == first  # nothing lost, nothing twice
    rows = _csv(out / "episodes.csv")
    assert [int(x["episode_id"]) for x in rows] == list(range(12))
    assert bad.returncode == 2 and "different config" in bad.stderr
    assert (out / "episodes.csv").read_text() == first  # nothing overwritten
    # the config names the episodes' file by its SHA-256 (the dataset's manifest), so a run
    # resumed on a regenerated, different dataset is refused rather than mixed
    from eval.jobs.datasets import get_dataset

    config = json.loads((out / "config.json").read_text())
    _, manifest = get_dataset("roomr", "test", 12, 0)
    assert config["dataset_sha256"] == manifest["npz_sha256"] and len(manifest["npz_sha256"]) == 64
    (out / "config.json").write_text(json.dumps(dict(config, dataset_sha256="0" * 64)))
    again = cli_many(args)[0]
    assert again.returncode == 2 and "different config" in again.stderr


def test_bad_input(tmp_path):
    cases = ((["--agent", "robot"], "Unknown agent 'robot'"),
             (["--set", "epsilon_d=far"], "needs a number"),
             (["--set", "wibble=3"], "Unknown parameter 'wibble'"),
             (["--episodes", "0"], "positive"),
             (["--dataset", "kitchen"], "Unknown dataset"),
             (["--episodes", "2", "--devices", "64"], "--devices must be between"),
             (["--episodes", "2", "--batch", "1", "--encoder", str(tmp_path / "no")],
              "No encoder checkpoint"))
    results = cli_many(*(["eval", *args, "--out", str(tmp_path / "x")] for args, _ in cases))
    for (args, needle), r in zip(cases, results):
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr
    # nothing claimed: the corrected command may use the same folder
    assert not (tmp_path / "x" / "config.json").exists()


def test_foreign_encoder_checkpoint_is_one_sentence(tmp_path):
    bad = tmp_path / "not_a_checkpoint"
    bad.mkdir()
    (bad / "encoder_config.json").write_text("{garbage")
    r = _eval("--encoder", str(bad), "--episodes", "1", "--batch", "1", "--out",
              str(tmp_path / "run"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert str(bad) in r.stderr


def test_compiled_programs_are_cached_on_disk(tmp_path, monkeypatch):
    """The second run of a config loads the episode program from $CAVR_CACHE/jax, and its
    lowered form from $CAVR_CACHE/jax-programs (no tracing), and gives the same rows;
    CAVR_JIT_CACHE=0 sets no cache."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "CAVR_PROGRAM_CACHE")}
    env.update(CAVR_CACHE=str(tmp_path / "cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    args = ("--agent", "null", "--episodes", "4", "--batch", "4")
    first = _eval(*args, "--out", str(tmp_path / "a"), env=env)
    assert first.returncode == 0, first.stderr
    entries = os.listdir(tmp_path / "cache" / "jax")
    assert entries  # the episode program (and smaller ones) were written
    second = _eval(*args, "--out", str(tmp_path / "b"), env=env)
    assert second.returncode == 0, second.stderr
    # what the run is doing while the program compiles (or loads), on stderr
    assert "eval null: compiling the episode program (" in first.stderr
    assert re.search(r"eval null: compiled in \d+\.\d s", first.stderr), first.stderr
    assert os.listdir(tmp_path / "cache" / "jax-programs")  # the lowered episode program
    assert re.search(r"eval null: loaded from the compilation cache \(the lowered program from "
                     r"the program cache: not traced\) in \d+\.\d s", second.stderr), second.stderr
    assert (tmp_path / "a" / "episodes.csv").read_text() == (
        tmp_path / "b" / "episodes.csv").read_text()
    import jax

    from eval.cli.main import enable_compile_cache

    before = jax.config.jax_compilation_cache_dir
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("CAVR_CACHE", str(tmp_path / "here"))
    monkeypatch.setenv("CAVR_JIT_CACHE", "0")
    try:
        enable_compile_cache()
        assert jax.config.jax_compilation_cache_dir == before  # turned off: nothing set
        monkeypatch.delenv("CAVR_JIT_CACHE")
        enable_compile_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "here" / "jax")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    # before JAX is imported, the cache is set through JAX's own variables and JAX stays
    # unimported (commands like --help and merge do not pay for it)
    probe = ("import sys; from eval.cli.main import enable_compile_cache; "
             "enable_compile_cache(); "
             "assert 'jax' not in sys.modules; import jax; "
             "print(jax.config.jax_compilation_cache_dir)")
    r = subprocess.run([sys.executable, "-c", probe], check=False, capture_output=True, text=True,
                       env=dict(env, CAVR_CACHE=str(tmp_path / "lazy")))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(tmp_path / "lazy" / "jax")


def test_resume_removes_temporary_files_of_a_killed_writer(tmp_path):
    """A run killed while it wrote a result leaves `NAME.<host>-<pid>.tmp`; claiming the
    folder again (the resume) removes this host's ones whose process is gone and keeps the
    rest (a live writer's, another host's)."""
    import socket

    from eval.jobs.runner import claim_run_folder

    out = tmp_path / "run"
    (out / "partial").mkdir(parents=True)
    config = {"command": "eval", "episodes": 2}
    claim_run_folder(str(out), config)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          check=True, capture_output=True, text=True)
    dead_pid = int(dead.stdout)  # that process has exited
    host = socket.gethostname()
    stale = [out / f"episodes.csv.{host}-{dead_pid}.tmp",
             out / "partial" / f"batch_00001.json.{host}-{dead_pid}.tmp"]
    kept = [out / f"metrics.json.{host}-{os.getpid()}.tmp",
            out / f"episodes.csv.other-host-{dead_pid}.tmp", out / "notes.txt"]
    for p in stale + kept:
        p.write_text("half")
    claim_run_folder(str(out), config)  # the rerun with the same config
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in kept)


def test_the_render_kernel_default_follows_the_backend(monkeypatch):
    """The whole-frame Pallas kernel on a GPU, the scan on a CPU; `--set` overrides both."""
    import jax

    from eval import config as C

    assert C.episode_config("cavr", "roomr", "quick", {}).render_kernel == "scan"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert C.episode_config("cavr", "roomr", "full", {}).render_kernel == "pallas-shade"
    assert C.episode_config("cavr", "roomr", "full", {"render_kernel": "scan"}).render_kernel \
        == "scan"
