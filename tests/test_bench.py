"""The benchmark commands run at tiny sizes (so they do not rot); no timing is asserted."""

import json
import subprocess
import sys

from cli_helpers import cli, cli_many, one_sentence

BENCHMARKS = ("render", "step", "episode", "sweep", "compile", "stages", "matching",
              "encoder")


def test_bench_render_and_step_write_json(tmp_path):
    runs = (("render", "--batch", "2", "--resolution", "8", "--reps", "1"),
            ("render", "--batch", "2", "--resolution", "8", "--reps", "1", "--chunks", "4",
             "--phases"),
            ("step", "--batch", "2", "--resolution", "8", "--reps", "1", "--parts"))
    outs = [tmp_path / f"b{i}.json" for i in range(len(runs))]
    # one interpreter for the three (one import of JAX and MuJoCo)
    for r in cli_many(*(("bench", *a, "--json", str(o)) for a, o in zip(runs, outs))):
        assert r.returncode == 0, r.stderr
    rec = json.loads(outs[0].read_text())
    assert rec["fast_fps"] > 0 and rec["ref_fps"] > 0 and rec["ratio"] > 0
    assert rec["batch"] == 2 and rec["resolution"] == 8 and "device" in rec
    assert set(rec["fast"]) == {"1", "1+cap"} and len(rec["capacity"]) == 4
    rec = json.loads(outs[1].read_text())
    assert set(rec["phases"]) == {"search", "render"} and rec["chunk"] == 4
    assert rec["phases"]["render"]["flops"] > rec["phases"]["search"]["flops"] > 0
    assert abs(rec["share"]["search"] + rec["share"]["shading"] - 1.0) < 1e-9
    rec = json.loads(outs[2].read_text())
    assert rec["fast"]["room_steps_per_s"] > 0 and rec["ref"]["room_steps_per_s"] > 0
    assert rec["fast_scan_rays"]["room_steps_per_s"] > 0
    assert rec["fast_pallas"]["room_steps_per_s"] > 0
    assert rec["fast_pallas_shade"]["room_steps_per_s"] > 0
    assert set(rec["parts"]) == {"render_s", "no_render_s", "nav_no_render_s"}
    assert all(v > 0 for v in rec["parts"].values())


def test_bench_bad_input(tmp_path):
    # a bad value in each kind of benchmark: one sentence naming the benchmark, exit code 2
    cases = ((("render", "--batch", "0"), "cavr bench render: --batch must be a positive "
              "integer, got 0."),
             (("render", "--chunks", "0,x"), "cavr bench render: --chunks takes positive "
              "integers, none, pallas"),
             (("step", "--reps", "-1"), "cavr bench step: --reps must be"),
             (("episode", "--episodes", "x"), "cavr bench episode: --episodes must"),
             (("sweep", "--param", "epsilon_d"), "cavr bench sweep: The following "
              "arguments are required: --values."),
             (("compile", "--top", "0"), "cavr bench compile: --top must be"),
             (("compile", "--preset", "huge"), "cavr bench compile: --preset: "),
             (("matching", "--size", "4", "0"), "cavr bench matching: --size must"),
             (("matching", "--tol", "tiny"), "cavr bench matching: --tol: "),
             (("encoder", "--embed-batch", "0"), "cavr bench encoder: --embed-batch"),
             (("wibble",), "cavr bench: "),
             ((), "cavr bench: The following arguments are required: BENCHMARK."))
    for (args, needle), r in zip(cases, cli_many(*(("bench", *a) for a, _ in cases))):
        assert one_sentence(r), (args, r.stderr)
        assert needle in r.stderr, (args, r.stderr)


def test_bench_help_lists_every_benchmark():
    r = cli("bench", "--help")
    assert r.returncode == 0, r.stderr
    listed = [line.split()[0] for line in r.stdout.splitlines()
              if line.startswith("    ") and not line.startswith("     ")]
    assert listed == list(BENCHMARKS), r.stdout
    r = cli("--help")
    assert r.returncode == 0 and all(b in r.stdout for b in BENCHMARKS)


def test_every_command_has_a_handler():
    """One parser: each leaf of the `cavr` tree names the function that runs it, and that
    function exists (imported here, as `cavr` would)."""
    import importlib

    from eval.cli.main import build_parser

    leaves = {("generate", "--out", "x"), ("dataset-stats",), ("eval",), ("ablate",),
              ("sweep", "--param", "p", "--values", "1"), ("visualize", "--episode", "0",
              "--out", "x"), ("render", "--episode", "0", "--out", "x"),
              ("merge", "--out", "x", "y"), ("train-encoder", "--out", "x"),
              ("train-visual-encoder", "--out", "x"), ("train-semantic", "--out", "x"),
              ("bench", "sweep", "--values", "1")} | {("bench", b) for b in BENCHMARKS
                                                      if b != "sweep"}
    for argv in sorted(leaves):
        args = build_parser().parse_args(list(argv))
        module, _, function = args.handler.partition(":")
        assert callable(getattr(importlib.import_module(module), function)), argv
        command = argv[:2] if argv[0] == "bench" else argv[:1]
        assert args.prog == " ".join(("cavr", *command)), argv  # errors name the command


def test_help_and_merge_import_no_jax(tmp_path):
    """`cavr --help`, `cavr bench --help` and `cavr merge` (a refusal here) stay light."""
    probe = ("import contextlib, io, sys; from eval.cli.main import main\n"
             "with contextlib.redirect_stdout(io.StringIO()):\n"
             "    codes = [main(['--help']), main(['bench', '--help']),\n"
             f"             main(['merge', '--out', {str(tmp_path / 'm')!r}, "
             f"{str(tmp_path / 'none')!r}])]\n"
             "assert codes == [0, 0, 2], codes\n"
             "assert 'jax' not in sys.modules, 'jax imported'\n")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "cavr merge: " in r.stderr and "is missing or not valid JSON" in r.stderr


def test_bench_matching_writes_json(tmp_path):
    out = tmp_path / "m.json"
    # size 1: one shape (1x1, n/2 rounds up to 1), so each solver compiles once (seconds)
    r = cli("bench", "matching", "--problems", "3", "--size", "1", "--json", str(out))
    assert r.returncode == 0, r.stderr
    rec = json.loads(out.read_text())
    assert rec["args"] == {"problems": 3, "size": [1], "seed": 0, "tol": 1e-5, "json": str(out)}
    methods = {"hungarian", "sinkhorn", "sinkhorn_bare", "auction"}
    assert len(rec["records"]) == 3 * len(methods)  # three weight families, four methods
    assert {r["method"] for r in rec["records"]} == methods
    assert all(r["problems"] == 3 and 0 <= r["optimum_rate"] <= 1 for r in rec["records"])
    hungarian = [r for r in rec["records"] if r["method"] == "hungarian"]
    assert all(r["optimum_rate"] == 1.0 and r["valid_rate"] == 1.0 for r in hungarian)
    assert "hungarian" in r.stdout and f"wrote {out}" in r.stdout
