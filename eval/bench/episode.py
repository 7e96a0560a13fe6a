"""`cavr bench episode` and `cavr bench sweep`: the compiled episode program, end to end.

    cavr bench episode [--episodes N] [--batch B] [--devices 1,2,4,8] [--preset quick|full|paper] [--level standard|hard]
                       [--set k=v ...] [--reps R] [--json F]
    cavr bench sweep --param epsilon_d --values 0.5,1,1.5 [--episodes N] [--batch B] ...

(their arguments: `eval.cli.bench_args`)

Both generate (or read from the cache) N `roomr` episodes of a split, build the program exactly
as `cavr eval` / the sweep do (`eval.config.episode_config`, `make_params`,
`load_encoder_params`), and for each requested device count put a batch's rooms on a `rooms`
mesh (`eval.scale.sharding`). Compilation is timed on its own (`.lower(...).compile()`); then one
batch runs untimed (warm-up) and R repetitions each run all N episodes in batches of B: inputs
placed on the mesh, the program, `block_until_ready`, outputs gathered to the host. The
figure is the median repetition. Scaling efficiency at n devices = (episodes/s at n) /
(n x episodes/s at 1). Memory: the allocator's peak (`memory_stats()['peak_bytes_in_use']`,
null on the CPU) and XLA's per-device buffer sizes of the compiled program
(`memory_analysis()`, available everywhere), each also per room.
"""

from __future__ import annotations

import dataclasses
import json
import re
import statistics
import time

import jax
import numpy as np

from eval.scale import sharding
from eval.errors import UsageError

COLLECTIVES = ("all-reduce", "all-gather", "all-to-all", "collective-permute",
               "reduce-scatter")
TARGETS = {"episodes_1000_s": 30.0, "compile_s": 60.0, "sweep_13x1000_s": 300.0,
           "bytes_per_room_at_64": 16e6}


def device_counts(text: str | None) -> list[int]:
    """The requested device counts, checked against the local devices (UsageError)."""
    avail = jax.local_device_count()
    if text is None:
        return [n for n in (1, 2, 4, 8, 16, 32, 64) if n <= avail]
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--devices expects comma-separated integers, got '{text}'.") from None
    if not counts or min(counts) < 1:
        raise UsageError(f"--devices counts must be positive, got '{text}'.")
    if max(counts) > avail:
        raise UsageError(f"--devices {max(counts)} exceeds the {avail} local "
                         f"{jax.local_devices()[0].platform} devices.")
    return counts


def setup(a):
    """(cfg, params, params_over, enc, host batches) as `cavr eval` would build them."""
    from envs import env as E
    from envs.dataset import DatasetError
    from eval import config as C
    from eval import episode as EP
    from eval.jobs.datasets import get_dataset
    from eval.jobs.runner import batches_of, episode_keys

    if a.episodes <= 0 or a.batch <= 0 or a.reps <= 0:
        raise UsageError(f"--episodes, --batch and --reps must be positive, got {a.episodes}, "
                         f"{a.batch} and {a.reps}.")
    if a.agent not in EP.AGENTS:
        raise UsageError(f"Unknown agent '{a.agent}' for the benchmark; known: "
                         f"{', '.join(EP.AGENTS)}.")
    params_over, static_over = C.parse_sets(a.set)
    cfg = C.episode_config(a.agent, "roomr", a.preset, static_over, a.level)
    from cavr_jax.encoder_io import EncoderCheckpointError
    try:
        _, enc = C.load_models(cfg, a.encoder)
    except (EncoderCheckpointError, OSError) as err:
        raise UsageError(f"--encoder '{a.encoder}' cannot be loaded: {err}") from None
    if enc.geometric is None:
        cfg = dataclasses.replace(cfg, use_encoder=False)
    try:
        arrays, _ = get_dataset("roomr", a.split, a.episodes, a.seed, a.data, a.level)
    except DatasetError as err:
        raise UsageError(str(err)) from None
    cfg = cfg.for_dataset(arrays)
    host = []
    for rows in batches_of(a.episodes, a.batch):
        pad = rows + [rows[-1]] * (a.batch - len(rows))  # one shape, as in run_batches
        host.append((len(rows), jax.device_get(E.tasks_from_dataset(arrays, pad)),
                     np.asarray(episode_keys(a.seed, arrays["episode_id"][pad]))))
    return cfg, C.make_params(params_over), params_over, enc, host


def _time_runs(compiled, inputs_of, host, reps: int) -> list[float]:
    """Warm-up on the first batch, then `reps` timed passes over every batch (place, run,
    block, gather)."""
    jax.block_until_ready(compiled(*inputs_of(host[0])))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        outs = [compiled(*inputs_of(b)) for b in host]
        jax.device_get(jax.block_until_ready(outs))
        times.append(time.perf_counter() - t0)
    return times


def collectives(compiled) -> dict:
    """How many cross-device operations of each kind the compiled program holds."""
    try:
        text = compiled.as_text()
    except Exception:  # noqa: BLE001
        return {}
    return {op: len(re.findall(rf"\b{op}(?:-start)?\(", text)) for op in COLLECTIVES}


def _memory(compiled, mesh, fresh, rooms_per_device: int) -> dict:
    rec = {"rooms_per_device": rooms_per_device, "collectives": collectives(compiled)}
    try:
        ma = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        ma = None
    if ma is not None:
        keys = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
                "alias_size_in_bytes", "generated_code_size_in_bytes")
        rec["compiled"] = {k: int(getattr(ma, k, 0) or 0) for k in keys}
        live = sum(rec["compiled"][k] for k in keys[:3]) - rec["compiled"]["alias_size_in_bytes"]
        rec["compiled_bytes"] = live
        rec["compiled_bytes_per_room"] = live / rooms_per_device
    used = list(mesh.devices.flat)
    peak = sharding.peak_bytes(fresh or used)
    rec["peak_bytes"] = peak
    rec["peak_includes_earlier_runs"] = not fresh and peak is not None
    rec["bytes_per_room"] = None if peak is None else peak / rooms_per_device
    return rec


def _compile_and_time(prog, inputs_of, host, reps: int):
    """(compiled, compile seconds, repetition times, median) of `prog` on the host batches."""
    t0 = time.perf_counter()
    compiled = prog.lower(*inputs_of(host[0])).compile()
    compile_s = time.perf_counter() - t0
    times = _time_runs(compiled, inputs_of, host, reps)
    return compiled, compile_s, times, statistics.median(times)


def _partitioned(program, mesh, partition: str, sweep: bool):
    return sharding.per_device(program, mesh, packed=sweep) if partition == "shard_map" \
        else program


def _record(a, what: str, cfg, params_over) -> dict:
    dev = jax.devices()[0]
    return {"bench": what, "device": f"{dev.platform}:{dev.device_kind}",
            "local_devices": jax.local_device_count(), "jax": jax.__version__,
            "episodes": a.episodes, "batch": a.batch, "resolution": cfg.resolution,
            "reps": a.reps, "agent": a.agent, "preset": a.preset, "level": a.level, "split": a.split,
            "seed": a.seed, "partition": a.partition, "params": params_over,
            "config": dataclasses.asdict(cfg),
            "targets": TARGETS, "runs": {}}


def bench_episode(a) -> dict:
    from eval import episode as EP

    counts = device_counts(a.devices)
    for n in counts:
        sharding.check_batch(a.batch, sharding.rooms_mesh(n))
    cfg, params, params_over, enc, host = setup(a)
    rec = _record(a, "episode", cfg, params_over)
    seen = set()
    for n in counts:
        mesh = sharding.rooms_mesh(n)
        place = sharding.placer(mesh)
        prog = _partitioned(EP.episode_program(cfg), mesh, a.partition, sweep=False)
        inputs_of = lambda b, place=place: place((params, b[1], enc, b[2]))  # noqa: E731
        compiled, compile_s, times, med = _compile_and_time(prog, inputs_of, host, a.reps)
        fresh = [d for d in mesh.devices.flat if d.id not in seen]
        seen |= {d.id for d in mesh.devices.flat}
        rec["runs"][str(n)] = {"devices": n, "episodes_per_s": a.episodes / med,
                               "median_s": med, "times_s": times, "compile_s": compile_s,
                               "seconds_per_1000_episodes": 1000.0 * med / a.episodes,
                               **_memory(compiled, mesh, fresh, a.batch // n)}
    base = rec["runs"].get("1", {}).get("episodes_per_s")
    for r in rec["runs"].values():
        r["speedup"] = None if base is None else r["episodes_per_s"] / base
        r["efficiency"] = None if base is None else r["speedup"] / r["devices"]
    top = rec["runs"][str(max(counts))]
    rec.update(episodes_per_s=top["episodes_per_s"], compile_s=top["compile_s"],
               peak_bytes=top["peak_bytes"], bytes_per_room=top["bytes_per_room"],
               reference={"what": "the same program on 1 device, same run",
                          "episodes_per_s": base},
               ratio=None if base is None else top["speedup"])
    return rec


def bench_sweep(a) -> dict:
    from eval import episode as EP

    from eval.jobs.sweep import parse_values

    values = parse_values(a.param, a.values)
    counts = device_counts(a.devices)
    for n in counts:
        if a.shard == "values" and len(values) % n:
            raise UsageError(f"{len(values)} values cannot be split over {n} devices.")
        if a.shard == "rooms":
            sharding.check_batch(a.batch, sharding.rooms_mesh(n))
    cfg, params, params_over, enc, host = setup(a)
    rec = _record(a, "sweep", cfg, params_over)
    rec.update(param=a.param, values=values, shard=a.shard)
    points = EP.sweep_points(params, a.param, values)
    if a.partition == "shard_map" and a.shard == "values":
        raise UsageError("--partition shard_map splits the rooms; use it with --shard rooms.")
    seen, v = set(), len(values)
    for n in counts:
        mesh = sharding.rooms_mesh(n)
        place = sharding.sweep_placer(mesh, shard_values=a.shard == "values")
        prog = _partitioned(EP.sweep_program(cfg), mesh, a.partition, sweep=True)
        ref_prog = _partitioned(EP.episode_program(cfg), mesh, a.partition, sweep=False)
        inputs_of = lambda b, place=place: place((points, b[1], enc, b[2]))  # noqa: E731
        compiled, compile_s, times, med = _compile_and_time(prog, inputs_of, host, a.reps)
        fresh = [d for d in mesh.devices.flat if d.id not in seen]
        seen |= {d.id for d in mesh.devices.flat}
        per_dev = a.batch * v // n
        run = {"devices": n, "sweep_s": med, "times_s": times, "compile_s": compile_s,
               "value_episodes_per_s": v * a.episodes / med,
               "seconds_per_13x1000": 13000.0 * med / (v * a.episodes),
               **_memory(compiled, mesh, fresh, per_dev)}
        if not a.skip_ref:
            # Reference: the episode program run once per value (its cost does not depend on
            # the value: every stage is a scan of fixed length), rooms on the same mesh.
            rplace = sharding.placer(mesh)
            p0 = EP.with_param(params, a.param, values[0])
            rin = lambda b, rplace=rplace: rplace((p0, b[1], enc, b[2]))  # noqa: E731
            t0 = time.perf_counter()
            rc = ref_prog.lower(*rin(host[0])).compile()
            run["reference_compile_s"] = time.perf_counter() - t0
            ref_s = v * statistics.median(_time_runs(rc, rin, host, a.reps))
            run["reference"] = {"what": "episode program once per value, same run",
                                "sweep_s": ref_s}
            run["ratio"] = ref_s / med
        rec["runs"][str(n)] = run
    top = rec["runs"][str(max(counts))]
    rec.update(sweep_s=top["sweep_s"], value_episodes_per_s=top["value_episodes_per_s"],
               compile_s=top["compile_s"], peak_bytes=top["peak_bytes"],
               reference=top.get("reference"), ratio=top.get("ratio"))
    return rec


def run(a) -> int:
    """`cavr bench episode|sweep` (`a.what`) from parsed arguments (`eval.cli.bench_args`):
    prints the record and, with `--json`, writes it."""
    from eval.jobs.files import write_json_atomic

    rec = bench_episode(a) if a.what == "episode" else bench_sweep(a)
    print(json.dumps(rec))
    if a.json:
        write_json_atomic(a.json, rec)
    return 0
