"""One evaluation over several hosts: each host runs its share of the batches on its own
devices, and the run folders' partial files are merged by episode id.

Every host generates (or reads from its cache) the same split from the same seed, so episode
ids, PRNG keys and batches agree everywhere; host `p` of `k` runs batches p, p + k, p + 2k, ...
(`host_batches`) over a `rooms` mesh of its local devices (`eval.scale.sharding`). Nothing crosses
hosts during the run, so no cross-host collectives are needed. The hosts either write into one
shared run folder (their partial files never collide) or into one folder each, merged
afterwards with

    cavr merge --out runs/all runs/host0 runs/host1

after which `cavr eval` with the same arguments and `--out runs/all` only assembles the results.
`docs/SCALING.md` has a worked example.

`cavr eval` uses this as follows: `initialize_from_env()` before anything touches a JAX
backend (in `eval.cli.main` before importing `eval.jobs.evaluate`; a second call returns the same
pair), `run_batches(..., batch_ids=host_batches(num_batches, p, k))`, then the results only
where `should_assemble(part_dir, num_batches, p, k)` is true.
"""

from __future__ import annotations

import glob
import json
import os
import re
import sys

from eval.errors import UsageError

ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
AUTO_VAR = "CAVR_DISTRIBUTED"  # =1: let jax.distributed detect SLURM, Open MPI, ...
CONFIG_KEYS_FREE = ("devices",)  # may differ between merged folders
_initialized: list = []


def initialize_from_env(environ=None, initialize=None) -> tuple[int, int]:
    """Calls `jax.distributed.initialize` when the environment asks for it; returns
    (process_index, process_count), (0, 1) for a single-host run.

    Explicit: JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES and
    JAX_PROCESS_ID, all three. Automatic: CAVR_DISTRIBUTED=1 and a cluster environment that
    `jax.distributed.initialize()` detects by itself (SLURM, Open MPI, ...). Must run before
    anything touches a JAX backend. `initialize` replaces `jax.distributed.initialize` (tests).
    """
    env = os.environ if environ is None else environ
    present = [k for k in ENV_VARS if env.get(k)]
    auto = env.get(AUTO_VAR, "") == "1"
    if not present and not auto:
        return 0, 1
    if present and len(present) < len(ENV_VARS):
        missing = [k for k in ENV_VARS if k not in present]
        raise UsageError(f"Multi-host runs need all of {', '.join(ENV_VARS)}; "
                         f"{', '.join(missing)} not set.")
    if present:
        try:
            count, index = int(env["JAX_NUM_PROCESSES"]), int(env["JAX_PROCESS_ID"])
        except ValueError:
            raise UsageError("JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers, got "
                             f"'{env['JAX_NUM_PROCESSES']}' and '{env['JAX_PROCESS_ID']}'.") \
                from None
        if not 0 <= index < count:
            raise UsageError(f"JAX_PROCESS_ID must be in 0..{count - 1}, got {index}.")
    if initialize is None:
        import jax
        initialize = jax.distributed.initialize
    if not _initialized:
        if present:
            initialize(coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
                       num_processes=count, process_id=index)
        else:
            initialize()
        _initialized.append(True)
    if present:
        return index, count
    import jax
    return jax.process_index(), jax.process_count()


def host_batches(num_batches: int, process_index: int, process_count: int) -> list[int]:
    """The batch ids host `process_index` of `process_count` runs (round-robin)."""
    if process_count < 1 or not 0 <= process_index < process_count:
        raise UsageError(f"Process index {process_index} is not in 0..{process_count - 1}.")
    return list(range(process_index, num_batches, process_count))


def _batch_files(part_dir: str, name: str = "batch") -> dict[int, str]:
    pat = re.compile(rf"{re.escape(name)}_(\d+)\.json$")
    out = {}
    for path in glob.glob(os.path.join(part_dir, f"{name}_*.json")):
        m = pat.search(os.path.basename(path))
        if m:
            out[int(m.group(1))] = path
    return out


def missing_batches(part_dir: str, num_batches: int, name: str = "batch") -> list[int]:
    have = _batch_files(part_dir, name)
    return [b for b in range(num_batches) if b not in have]


def barrier(name: str, timeout_s: float | None = None) -> None:
    """Waits for every process at `name` (the distributed runtime's coordination service; no
    device collectives). A no-op in a single-process run."""
    import jax
    if jax.process_count() == 1:
        return
    from jax._src import distributed
    client = distributed.global_state.client
    if client is None:
        return
    timeout_s = float(os.environ.get("CAVR_BARRIER_TIMEOUT_S", 86400) if timeout_s is None
                      else timeout_s)
    client.wait_at_barrier(name, int(timeout_s * 1000))


def should_assemble(part_dir: str, num_batches: int, process_index: int,
                    process_count: int, name: str = "batch") -> bool:
    """After a host ran its share: True on the one process that should write the results.
    Waits for all processes first; process 0 assembles when every batch file is in
    `part_dir` (a shared folder), and otherwise says how to finish (per-host folders)."""
    if process_count == 1:
        return True
    barrier(f"cavr-{name}-done")
    if process_index != 0:
        return False
    missing = missing_batches(part_dir, num_batches, name)
    if missing:
        print(f"{len(missing)} of {num_batches} batches are not in '{part_dir}' (other hosts' "
              "folders); merge them with `cavr merge`, then rerun with the same arguments.",
              file=sys.stderr)
        return False
    return True


def _load_json(path: str):
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        raise UsageError(f"'{path}' is missing or not valid JSON.") from None


def _free(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in CONFIG_KEYS_FREE}


def merge_runs(folders, out: str, name: str = "batch") -> dict:
    """Merges run folders' `partial/<name>_NNNNN.json` rows by episode id into `out`.

    Refuses (UsageError) when the folders' config.json differ in anything but `devices`, when
    an episode id appears twice with different rows, or in two different batches. Writes
    `out/config.json` and one partial file per batch, so that `cavr eval` with the same
    arguments on `out` assembles without running anything. Returns a summary."""
    from eval.jobs.files import write_json_atomic

    srcs = list(dict.fromkeys(os.path.realpath(f) for f in folders))
    if os.path.exists(os.path.join(out, "config.json")):
        srcs.append(os.path.realpath(out))  # an existing target takes part (checked too)
        srcs = list(dict.fromkeys(srcs))
    if not srcs:
        raise UsageError("Give at least one run folder to merge.")
    configs = [_load_json(os.path.join(f, "config.json")) for f in srcs]
    for f, c in zip(srcs[1:], configs[1:]):
        if _free(c) != _free(configs[0]):
            diff = sorted(k for k in set(c) | set(configs[0])
                          if k not in CONFIG_KEYS_FREE and c.get(k) != configs[0].get(k))
            raise UsageError(f"Run folders '{srcs[0]}' and '{f}' hold different configs "
                             f"({', '.join(diff)}); only devices may differ.")
    by_episode: dict[int, tuple[int, str, str]] = {}  # id -> (batch, row json, folder)
    batches: dict[int, dict] = {}
    for f in srcs:
        for b, path in sorted(_batch_files(os.path.join(f, "partial"), name).items()):
            part = _load_json(path)
            entry = batches.setdefault(b, {"rows": [], "seconds": part.get("seconds"),
                                           "merged_from": []})
            entry["merged_from"].append(f)
            for row in part.get("rows", []):
                eid, text = int(row["episode_id"]), json.dumps(row, sort_keys=True)
                if eid in by_episode:
                    ob, otext, of = by_episode[eid]
                    if ob != b:
                        raise UsageError(f"Episode {eid} is in batch {ob} of '{of}' and in "
                                         f"batch {b} of '{f}'; these runs cannot be merged.")
                    if otext != text:
                        raise UsageError(f"Episode {eid} has different results in '{of}' and "
                                         f"'{f}'; these runs cannot be merged.")
                    continue
                by_episode[eid] = (b, text, f)
                entry["rows"].append(row)
    os.makedirs(os.path.join(out, "partial"), exist_ok=True)
    for b, entry in sorted(batches.items()):
        entry["rows"].sort(key=lambda r: r["episode_id"])
        write_json_atomic(os.path.join(out, "partial", f"{name}_{b:05d}.json"), entry)
    write_json_atomic(os.path.join(out, "config.json"), configs[0])
    return {"out": out, "folders": srcs, "batches": sorted(batches),
            "episodes": len(by_episode)}


def run(args) -> int:
    """`cavr merge` from parsed arguments (`eval.cli.main`): merges and prints the summary;
    UsageError / OSError for folders that cannot be merged."""
    print(json.dumps(merge_runs(args.folders, args.out, args.name)))
    return 0
