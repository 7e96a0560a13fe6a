"""Rooms sharded over devices (`cavr eval --devices N`) and the multi-host helpers.

The device count of the CPU backend must be fixed before JAX initialises, so the sharded runs
are subprocesses with XLA_FLAGS=--xla_force_host_platform_device_count=4 (conftest's `env4`).
They share the session's JAX compilation cache; the 1- and 4-device programs differ, so each
is compiled. Tests that compare with the 4-room evaluation (the sweep, the ablation, the noisy
eval, the stages benchmark) sit here, beside it.
"""

import concurrent.futures
import csv
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from cli_helpers import TINY as TINY_STAGES
from cli_helpers import cli_many, read_csv

from eval import episode as EP
from eval import results as R
from eval.chained import STAGES
from eval.errors import UsageError
from eval.jobs import program_cache as PC
from eval.scale import multihost

TINY = ("--episodes", "4", "--batch", "4", *TINY_STAGES)


def _eval_cmd(*args):
    return [sys.executable, "-m", "eval.cli.main", "eval", *args]


def _eval(env, *args):
    return subprocess.run(_eval_cmd(*args), capture_output=True, text=True, env=env)


def _both(env, args1, args4):
    """Runs two `cavr eval`s at once (the compiles dominate; the CPU has two cores)."""
    procs = [subprocess.Popen(_eval_cmd(*a), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for a in (args1, args4)]
    outs = [p.communicate() for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err


NOISY = ("--set", "depth_noise=1.5", "--set", "depth_dropout=0.5", "--set", "rgb_noise=0.03",
         "--set", "exposure_change=0.2", "--set", "pose_drift=0.005", "--set",
         "heading_drift=0.5", "--set", "move_noise=0.02")


# Run in the fixture's 4-device interpreter after its `cavr eval` (argv[1]: that eval's
# arguments as JSON, argv[2]: a scratch run folder, argv[3]: where the JSON result goes). The
# program's outputs really live on 4 devices (the eval's program again, traced and compiled
# in this interpreter already), and `sharding.per_device` (shard_map, what `cavr eval` runs on
# several devices) has no collectives. (Plain `jit` over sharded inputs gives the same rows
# but inserts all-reduces in every vmapped while_loop; see docs/SCALING.md.)
PER_DEVICE_CHECK = r"""
import json, sys
import numpy as np
from eval import episode as EP
from eval import results as R
from eval.jobs import evaluate as ev
from eval.scale import sharding
from eval.bench.episode import collectives
from eval.cli.main import build_parser, main
from eval.jobs.runner import episode_keys
from envs import env as E
eval_argv, scratch, result = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3]
assert main(["eval", *eval_argv]) == 0
out_at = eval_argv.index("--out") + 1
args = build_parser().parse_args(["eval", *eval_argv[:out_at], scratch, *eval_argv[out_at + 1:]])
cfg, params, arrays, n, _, enc, _ = ev.prepare(args, "eval")
mesh = sharding.rooms_mesh(4)
inputs = sharding.placer(mesh)((params, E.tasks_from_dataset(arrays, [0, 1, 2, 3]),
                                enc, episode_keys(0, arrays["episode_id"][:4])))
compiled = sharding.per_device(EP.episode_program(cfg), mesh).lower(*inputs).compile()
out = compiled(*inputs)
res = {"per_device": {"devices": len(sharding.mesh_devices(out)),
                      "shards": len(out["success"].addressable_shards),
                      "collectives": sum(collectives(compiled).values()),
                      "rows": R.episode_rows(arrays, [0, 1, 2, 3],
                                             {k: np.asarray(v) for k, v in out.items()})}}
res["inputs"] = len(inputs[1].start_qpos.sharding.device_set)
# `cavr sweep` / `cavr ablate` on several devices: a packed sweep program (the episode
# program's signature, outputs (V, B)) per device, here a cheap stand-in
import jax, jax.numpy as jnp
def packed(pv, tasks, enc, keys):
    q = tasks.start_qpos.sum(-1)
    return {"v": pv[0][:, None] * q[None] + jax.random.uniform(keys[0], ())}
pv = (jnp.asarray([0.5, 2.0], jnp.float32), params)
args = sharding.placer(mesh)((pv,) + inputs[1:])
got = sharding.per_device(jax.jit(packed), mesh, packed=True)(*args)["v"]
v = np.asarray(got)
want = np.stack([np.asarray(packed(pv, jax.tree.map(lambda x: x[i:i + 1], inputs[1]),
                                   None, inputs[3][i:i + 1])["v"])[:, 0] for i in range(4)], 1)
res["sweep"] = {"devices": len(sharding.mesh_devices(got)), "shards": len(got.addressable_shards),
                "shape": list(v.shape), "equal": bool(np.array_equal(v, want))}
with open(result, "w") as fh:
    json.dump(res, fh)
"""


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory, env4):
    """The 4-room tiny `cavr eval` on 1 and on 4 devices, run at once: (d1, d4) folders.
    The 4-device interpreter then runs `PER_DEVICE_CHECK` (`per_device.json` beside d4).
    While the 4-device program compiles, the 1-device interpreter also runs the noisy
    evaluation twice with one seed (`noisy_a`, `noisy_b` beside d1): the same compiled
    program, since the noise is traced."""
    tmp = tmp_path_factory.mktemp("tiny_runs")
    d1, d4 = tmp / "d1", tmp / "d4"
    one = [("eval", *TINY, "--devices", "1", "--out", str(d1))] + [
        ("eval", *TINY, "--devices", "1", *NOISY, "--out", str(tmp / n))
        for n in ("noisy_a", "noisy_b")]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        many = pool.submit(cli_many, *one, env=env4)
        four = pool.submit(subprocess.run, [
            sys.executable, "-c", PER_DEVICE_CHECK,
            json.dumps([*TINY, "--devices", "4", "--out", str(d4)]), str(tmp / "scratch"),
            str(tmp / "per_device.json")], capture_output=True, text=True, env=env4)
        runs = many.result() + [four.result()]
    for r in runs:
        assert r.returncode == 0, r.stderr[-3000:]
    return d1, d4


SWEEP_VALUES = ("1", "1.5", "3", "5")


@pytest.fixture(scope="module")
def sweep_runs(tmp_path_factory):
    """`cavr sweep` of epsilon_d over 4 values of 1 room, then `cavr ablate` of the
    closer-aligned-retrace row, in one interpreter: the ablation's program is the sweep's (4
    values of 1 room, every parameter traced), so the compiled program serves both. The
    folder holds `sweep/` and `ablate/`."""
    tmp = tmp_path_factory.mktemp("sweep_runs")
    one = ("--episodes", "1", "--batch", "1", *TINY_STAGES)
    runs = cli_many(("sweep", "--param", "epsilon_d", "--values", ",".join(SWEEP_VALUES), *one,
                     "--out", str(tmp / "sweep")),
                    ("ablate", "--exploration", "cavr", *one, "--out", str(tmp / "ablate")))
    for r in runs:
        assert r.returncode == 0, r.stderr[-3000:]
    return tmp


def test_sharded_eval_equals_single_device(tiny_runs):
    d1, d4 = tiny_runs
    # Bitwise: the same text, not just close numbers (one room per device vs four on one
    # device gives the same floats on the CPU backend).
    assert (d1 / "episodes.csv").read_text() == (d4 / "episodes.csv").read_text()
    m1 = json.loads((d1 / "metrics.json").read_text())
    m4 = json.loads((d4 / "metrics.json").read_text())
    assert m1["eval/devices"] == 1 and m4["eval/devices"] == 4
    with open(d4 / "episodes.csv") as fh:
        assert [int(r["episode_id"]) for r in csv.DictReader(fh)] == [0, 1, 2, 3]

    # (the checks ran in the 4-device interpreter after its eval: `PER_DEVICE_CHECK`)
    got = json.loads((d4.parent / "per_device.json").read_text())
    assert got["inputs"] == 4
    with open(d1 / "episodes.csv") as fh:
        want = list(csv.DictReader(fh))
    assert got["sweep"] == {"devices": 4, "shards": 4, "shape": [2, 4], "equal": True}
    assert got["per_device"]["devices"] == 4 and got["per_device"]["shards"] == 4
    exact = [json.dumps({k: float(v) for k, v in row.items()})
             for row in got["per_device"]["rows"]]
    assert exact == [json.dumps({k: float(v) for k, v in row.items()}) for row in want]
    assert got["per_device"]["collectives"] == 0


def test_null_agent_sharded_and_bad_device_counts(tmp_path, env4):
    base = ("--agent", "null", "--episodes", "8", "--batch", "4")
    _both(env4, base + ("--devices", "1", "--out", str(tmp_path / "n1")),
          base + ("--devices", "4", "--out", str(tmp_path / "n4")))
    assert (tmp_path / "n1" / "episodes.csv").read_text() == \
        (tmp_path / "n4" / "episodes.csv").read_text()
    for args, needle in ((("--devices", "5"), "--devices must be between 1 and 4"),
                         (("--batch", "6", "--devices", "4"), "must be a multiple of the 4")):
        r = _eval(env4, "--agent", "null", "--episodes", "4", "--batch", "4", *args,
                  "--out", str(tmp_path / f"bad{args[1]}"))
        assert r.returncode == 2, r.stderr
        assert needle in r.stderr and "Traceback" not in r.stderr
        line = [x for x in r.stderr.splitlines() if x.startswith("cavr eval:")]
        assert len(line) == 1 and line[0].count(". ") == 0 and line[0].endswith(".")


def test_sweep_is_one_program_that_equals_separate_evaluations(sweep_runs, tiny_runs):
    """`cavr sweep`: 4 values of 1 room in one vmapped program (every parameter is traced, so
    sweeping epsilon_d or match_weights is one compiled program); its summary is the mean of
    its rows, and the value 1.5 (the default) gives what `cavr eval` gave on that episode (the
    first row of the 4-room run above)."""
    sw = sweep_runs / "sweep"
    summary = read_csv(sw / "sweep.csv")
    assert [row["epsilon_d"] for row in summary] == list(SWEEP_VALUES)
    rows = read_csv(sw / "sweep_episodes.csv")
    assert len(rows) == 4 and (sw / "sweep.png").stat().st_size > 10_000
    metrics = json.loads((sw / "metrics.json").read_text())
    for v in SWEEP_VALUES:
        sel = [x for x in rows if float(x["epsilon_d"]) == float(v)]
        mean = sum(float(x["success"]) for x in sel) / len(sel)
        assert abs(metrics["sweep/by_value"][v]["unshuffle/success"]["mean"] - mean) < 1e-9
        assert abs(float(next(s for s in summary if s["epsilon_d"] == v)["success"]) - mean) < 1e-9
    ev = read_csv(tiny_runs[0] / "episodes.csv")[:1]
    sel = [x for x in rows if float(x["epsilon_d"]) == 1.5]
    assert len(ev) == len(sel) == 1
    for a, b in zip(ev, sel):
        assert a["episode_id"] == b["episode_id"]
        for k in ("success", "fixed_strict", "steps_walkthrough", "matches"):
            assert float(a[k]) == float(b[k]), k
        for k in ("energy_remaining", "coverage", "objects_seen_close"):
            assert abs(float(a[k]) - float(b[k])) < 1e-4, k
    # another value is another walk: the smallest epsilon_d walks at least as long
    steps = {float(x["epsilon_d"]): float(x["steps_walkthrough"]) for x in rows}
    assert steps[1.0] >= steps[5.0]


def test_ablation_table_has_every_cell(sweep_runs, tiny_runs):
    """`cavr ablate`: the closer-aligned-retrace row under the four matching weights is one
    sweep program over the weight modes, the sweep's program above (4 values of 1 room), run
    after the sweep in its interpreter, so the compiled program is reused. Its cell with the
    default weights is what `cavr eval` gave on that episode. (The coverage and semantic rows
    are that program with another walk: the walks are tested in tests/test_walkthrough.py and
    tests/test_semantic.py.)"""
    out = sweep_runs / "ablate"
    md = (out / "ablation.md").read_text()
    body = [x for x in md.splitlines() if x.startswith("| closer")]
    assert len(body) == 4 and all(x.count("[") == 4 for x in body), md
    rows = read_csv(out / "episodes.csv")
    assert [(x["exploration"], x["match_weights"]) for x in rows] == [
        ("cavr", w) for w in EP.MATCH_MODES]
    assert json.loads((out / "config.json").read_text())["exploration"] == ["cavr"]
    default = EP.MATCH_MODES[int(EP.default_params().match_weights)]
    got = next(x for x in rows if x["match_weights"] == default)
    want = read_csv(tiny_runs[0] / "episodes.csv")[0]
    assert got["episode_id"] == want["episode_id"]
    for k in ("success", "fixed_strict", "steps_walkthrough", "matches"):
        assert float(got[k]) == float(want[k]), k
    assert abs(float(got["energy_remaining"]) - float(want["energy_remaining"])) < 1e-4
    # the walk does not depend on the matching weights: every cell walked the same steps
    assert len({x["steps_walkthrough"] for x in rows}) == 1


def test_noisy_eval_is_reproducible_and_reaches_the_agent_only(tiny_runs):
    """Sensor noise (envs.sensors) through `cavr eval`: the 1-device program of the fixture
    (the noise is traced), twice in its interpreter. The same seed twice gives the same noisy
    run bitwise; the ground truth (start energy) is the noiseless run's, what the agent saw
    is not."""
    na, nb = (tiny_runs[0].parent / n for n in ("noisy_a", "noisy_b"))
    a, b = ((n / "episodes.csv").read_text() for n in (na, nb))
    assert a == b
    ra, re_ = read_csv(na / "episodes.csv"), read_csv(tiny_runs[0] / "episodes.csv")
    assert [x["start_energy"] for x in ra] == [x["start_energy"] for x in re_]
    agent_side = ("aligned_frames", "coverage", "entities_moved", "steps_walkthrough")
    assert any(x[k] != y[k] for x, y in zip(ra, re_) for k in agent_side)


# --- multi-host helpers (no real processes) ------------------------------------------------

def test_bench_stages_chains_to_the_evaluated_episodes(tmp_path, capsys, tiny_runs):
    """`cavr bench stages` times the episode's five stages as separate programs; chained, they
    give the 4-room evaluation's episodes (the whole program, `--skip-whole` here, is that
    evaluation's)."""
    from eval.cli.main import main

    d1, _ = tiny_runs
    out = tmp_path / "s.json"
    assert main(["bench", "stages", *TINY, "--reps", "1", "--skip-whole", "--json",
                 str(out)]) == 0
    rec = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert json.loads(printed.strip().splitlines()[-1]) == rec
    assert set(rec["stages"]) == set(STAGES) and rec["largest"] in STAGES
    for name, r in rec["stages"].items():
        assert r["median_s"] > 0 and r["compile_s"] > 0 and f"  {name} " in printed
    assert sum(r["share"] for r in rec["stages"].values()) == pytest.approx(1.0)
    assert rec["steps"] == {"walkthrough": 31, "unshuffle": 31, "rearrange": 60, "settle": 20}
    for name in ("walkthrough", "unshuffle", "rearrange"):
        assert 0 < rec["stages"][name]["environment_share"] <= 1
    assert set(rec["environment"]) == {"env_walkthrough", "env_unshuffle", "env_rearrange",
                                       "render"}
    assert "whole" not in rec
    rows = read_csv(d1 / "episodes.csv")
    for k, got in rec["episode_metrics"].items():
        assert got == pytest.approx([float(r[k]) for r in rows], abs=1e-5), k
    assert main(["bench", "stages", "--agent", "null"]) == 2
    assert capsys.readouterr().err.strip() == ("cavr bench stages: --agent null never acts: "
                                               "its episode has no stages to time.")
    # `cavr bench compile --stages-threads 2`'s part: the same five programs traced, lowered
    # and compiled two at a time (from XLA's cache now, so this costs the tracing)
    from eval.bench.compile import split_compile
    from eval.bench.episode import setup
    from eval.cli.main import build_parser

    cfg, params, _, models, host = setup(build_parser().parse_args(["bench", "stages", *TINY]))
    rec = split_compile(cfg, params, models, host[0][1], host[0][2], 2)
    assert rec["threads"] == 2 and list(rec["stages"]) == list(STAGES)
    for r in rec["stages"].values():
        assert r["trace_s"] > 0 and r["lower_s"] > 0 and r["compile_s"] > 0
    assert rec["total_s"] == pytest.approx(rec["trace_lower_s"] + rec["compile_wall_s"])
    assert rec["compile_wall_s"] <= sum(r["compile_s"] for r in rec["stages"].values()) + 0.05


def test_split_compile_eval_gives_the_whole_programs_rows(tmp_path, capsys, tiny_runs):
    """`cavr eval --compile split` runs the five stage programs (`eval.chained`) and writes
    the rows of the whole program's 4-room evaluation, to the byte; its bad input is one
    sentence. (The stages test above compiled these same programs in this process: `cavr
    bench stages` places its inputs on one device as `cavr eval` does.)"""
    from eval.cli.main import main

    d1, _ = tiny_runs
    programs = PC.programs_dir()
    before = set(programs.iterdir()) if programs.is_dir() else set()
    out = tmp_path / "split"
    assert main(["eval", *TINY, "--compile", "split", "--out", str(out)]) == 0
    assert (out / "episodes.csv").read_text() == (d1 / "episodes.csv").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["eval/compile"] == "split" and metrics["eval/devices"] == 1
    assert json.loads((d1 / "metrics.json").read_text())["eval/compile"] == "whole"
    assert len(set(programs.iterdir()) - before) == len(STAGES)  # each stage's lowered form
    capsys.readouterr()
    # warm: the five lowered stages come from the program cache, nothing is traced
    assert main(["eval", *TINY, "--compile", "split", "--out", str(tmp_path / "warm")]) == 0
    assert "the lowered program from the program cache: not traced" in capsys.readouterr().err
    assert (tmp_path / "warm" / "episodes.csv").read_text() == (d1 / "episodes.csv").read_text()
    for args, needle in ((("--devices", "4"), "--compile split runs on one device, got "
                          "--devices 4"),
                         (("--agent", "null"), "--agent null never acts")):
        assert main(["eval", *TINY, "--compile", "split", *args,
                     "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("cavr eval: ") and needle in err and "\n" not in err
        assert not (tmp_path / "bad").exists()  # refused before the run folder is claimed


def test_compile_auto_splits_on_a_many_core_gpu_host_only():
    """`--compile auto` (the default) resolves to split on a GPU host with 8 or more cores, one
    device and an agent that acts; to whole otherwise; `whole` and `split` stay as given."""
    from types import SimpleNamespace

    from eval.jobs.evaluate import resolve_compile

    one, four = SimpleNamespace(devices=np.zeros(1)), SimpleNamespace(devices=np.zeros(4))
    auto = SimpleNamespace(compile="auto", agent="cavr")
    assert resolve_compile(auto, one, "gpu", 16) == "split"
    assert resolve_compile(auto, one, "gpu", 8) == "split"
    assert resolve_compile(auto, one, "gpu", 7) == "whole"
    assert resolve_compile(auto, one, "cpu", 64) == "whole"
    assert resolve_compile(auto, four, "gpu", 16) == "whole"
    assert resolve_compile(SimpleNamespace(compile="auto", agent="null"), one, "gpu", 16) == "whole"
    assert resolve_compile(SimpleNamespace(compile="whole", agent="cavr"), one, "gpu", 16) == "whole"
    assert resolve_compile(SimpleNamespace(compile="split", agent="cavr"), one, "cpu", 2) == "split"


def test_host_batches_partition():
    for nb in (0, 1, 5, 12, 13):
        for k in (1, 2, 3, 8):
            shares = [multihost.host_batches(nb, p, k) for p in range(k)]
            flat = sorted(b for s in shares for b in s)
            assert flat == list(range(nb))  # complete and disjoint
            assert max(map(len, shares)) - min(map(len, shares)) <= 1
    with pytest.raises(UsageError):
        multihost.host_batches(4, 2, 2)


def test_initialize_from_env():
    calls = []
    init = lambda **kw: calls.append(kw)  # noqa: E731
    assert multihost.initialize_from_env({}, init) == (0, 1) and not calls
    with pytest.raises(UsageError, match="JAX_PROCESS_ID"):
        multihost.initialize_from_env({"JAX_COORDINATOR_ADDRESS": "h:1",
                                       "JAX_NUM_PROCESSES": "2"}, init)
    with pytest.raises(UsageError, match="0..1"):
        multihost.initialize_from_env({"JAX_COORDINATOR_ADDRESS": "h:1",
                                       "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "2"}, init)
    multihost._initialized.clear()
    try:
        got = multihost.initialize_from_env({"JAX_COORDINATOR_ADDRESS": "h0:1234",
                                             "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"},
                                            init)
    finally:
        multihost._initialized.clear()
    assert got == (1, 2)
    assert calls == [{"coordinator_address": "h0:1234", "num_processes": 2, "process_id": 1}]


def _host_run(out, process_index, process_count, extra=()):
    """What a host of a multi-host `cavr eval` does: claim the folder, run its batches."""
    import functools

    from eval.jobs import evaluate as ev
    from eval.cli.main import build_parser
    from eval.jobs.runner import batches_of, run_batches

    args = build_parser().parse_args(["eval", "--agent", "null", "--episodes", "8", "--batch",
                                      "2", "--out", str(out), *extra])
    cfg, params, arrays, n, _, enc, _ = ev.prepare(args, "eval")
    ids = multihost.host_batches(len(batches_of(n, args.batch)), process_index, process_count)
    run_batches(EP.episode_program(cfg), params, arrays, n, args.batch, args.seed, enc,
                os.path.join(str(out), "partial"), functools.partial(R.episode_rows, arrays),
                desc="host", batch_ids=ids)
    return ids


def test_merge_runs_equals_single_run(tmp_path, env4):
    assert _host_run(tmp_path / "h0", 0, 2) == [0, 2]
    assert _host_run(tmp_path / "h1", 1, 2) == [1, 3]
    assert multihost.missing_batches(str(tmp_path / "h0" / "partial"), 4) == [1, 3]
    summary = multihost.merge_runs([tmp_path / "h0", tmp_path / "h1"], str(tmp_path / "all"))
    assert summary["batches"] == [0, 1, 2, 3] and summary["episodes"] == 8
    single = ("--agent", "null", "--episodes", "8", "--batch", "2")
    r = _eval(env4, *single, "--out", str(tmp_path / "all"), "--devices", "1")  # assembles
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "all" / "metrics.json").read_text())["eval/compile_s"] == 0
    r = _eval(env4, *single, "--out", str(tmp_path / "one"), "--devices", "2")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "all" / "episodes.csv").read_text() == \
        (tmp_path / "one" / "episodes.csv").read_text()
    # merging again (the target included) is idempotent
    multihost.merge_runs([tmp_path / "h0", tmp_path / "h1"], str(tmp_path / "all"))

    # refusals: another config; an episode with other results
    _host_run(tmp_path / "other", 0, 1, ("--seed", "1"))
    with pytest.raises(UsageError, match="different configs") as err:
        multihost.merge_runs([tmp_path / "h0", tmp_path / "other"], str(tmp_path / "m2"))
    assert "seed" in str(err.value)
    part = tmp_path / "h1" / "partial" / "batch_00001.json"
    rec = json.loads(part.read_text())
    rec["rows"][0]["success"] = 1.0 - rec["rows"][0]["success"]
    part.write_text(json.dumps(rec))
    with pytest.raises(UsageError, match="different results"):
        multihost.merge_runs([tmp_path / "h1", tmp_path / "all"], str(tmp_path / "m3"))
    r = subprocess.run([sys.executable, "-m", "eval.cli.main", "merge", "--out",
                        str(tmp_path / "m4"), str(tmp_path / "h0"), str(tmp_path / "other")],
                       capture_output=True, text=True, env=env4)
    assert r.returncode == 2 and "different configs" in r.stderr and "Traceback" not in r.stderr


HOST_SCRIPT = textwrap.dedent("""
    import functools, os, sys, time
    from eval.scale import multihost
    pidx, pcount = multihost.initialize_from_env()  # before anything touches a backend
    # eval.jobs.files / eval.jobs.datasets use fixed temporary and probe names, which race when
    # two hosts claim one folder at the same instant: stagger the claims.
    time.sleep(3 * pidx)
    from eval.jobs import evaluate as ev
    from eval import results as R
    from eval.scale import sharding
    from eval.cli.main import build_parser
    from eval.jobs.runner import batches_of, run_batches
    from eval import episode as EP
    args = build_parser().parse_args(["eval", "--agent", "null", "--episodes", "8",
                                      "--batch", "2", "--out", sys.argv[1]])
    cfg, params, arrays, n, _, enc, _ = ev.prepare(args, "eval")
    part, nb = os.path.join(args.out, "partial"), len(batches_of(n, args.batch))
    run_batches(EP.episode_program(cfg), params, arrays, n, args.batch, args.seed, enc,
                part, functools.partial(R.episode_rows, arrays), desc="host",
                place=sharding.placer(sharding.rooms_mesh(None)),
                batch_ids=multihost.host_batches(nb, pidx, pcount))
    print("ASSEMBLE" if multihost.should_assemble(part, nb, pidx, pcount) else "SKIP", pidx)
""")


def test_two_real_processes_share_a_folder(tmp_path, env4):
    """Two local processes through jax.distributed (2 CPU devices each), one shared folder:
    each runs its batches, the barrier holds, process 0 alone assembles."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(env4, XLA_FLAGS=env4["XLA_FLAGS"].replace("count=4", "count=2"),
               JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2")
    procs = [subprocess.Popen([sys.executable, "-c", HOST_SCRIPT, str(tmp_path / "run")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=dict(env, JAX_PROCESS_ID=str(i))) for i in (0, 1)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in outs]
    assert outs[0][0].split()[-2:] == ["ASSEMBLE", "0"] and outs[1][0].split()[-2:] == ["SKIP", "1"]
    assert multihost.missing_batches(str(tmp_path / "run" / "partial"), 4) == []
