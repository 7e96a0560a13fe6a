"""`cavr eval`: run an agent over a split in batches and score it with the RoomR metrics.

Every agent of `cavr_jax.registry` (`cavr` by default, `coverage`, `category`, `oracle`,
`null`) runs through the one compiled episode program (`eval.episode`) on `roomr` or
`mrmir`. Batches are written to
`partial/` as they finish, so a killed run resumes where it stopped when rerun with the same
arguments; `episodes.csv` and `metrics.json` are assembled at the end (temporary name, then
rename).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax

from eval import config as C
from eval import episode as EP
from eval import memory
from eval import results as R
from eval.errors import UsageError
from eval.jobs.datasets import get_dataset
from eval.jobs.files import write_json_atomic
from eval.jobs.program_cache import own_program_id
from eval.jobs.runner import batches_of, claim_run_folder, collect_rows, run_batches, \
    write_csv_atomic
from eval.scale import multihost, sharding


def prepare(args, command: str, extra: dict | None = None):
    """Checks the request, claims the run folder and loads data and encoder.

    Returns (cfg, params, arrays, n, enc_cfg, models, mesh): `models` the learned parts
    (`cavr_jax.agent.Models`, `eval.config.load_models`); `mesh` is the `rooms` mesh
    the batches are sharded over (`sharding.batch_mesh`, which checks --devices and --batch)."""
    from envs.dataset import check_request

    C.check_agent(args.agent)
    check_request(args.dataset, args.split, args.episodes)
    params_over, static_over = C.parse_sets(args.set)
    cfg = C.episode_config(args.agent, args.dataset, args.preset, static_over, args.level)
    mesh = sharding.batch_mesh(args.batch, args.devices)
    memory.check_fits(cfg, args.batch // mesh.devices.size)  # before any data or compile
    enc_cfg, models = C.load_models(cfg, args.encoder, getattr(args, "visual_encoder", None),
                                    getattr(args, "semantic_model", None))
    # the cheap checks above come before a dataset may be generated, and every check before
    # the folder is claimed: a mistyped option leaves no config.json behind that would
    # refuse the corrected command as a different run
    arrays, manifest = get_dataset(args.dataset, args.split, args.episodes, args.seed, args.data,
                                   args.level)
    if manifest["family"] != args.dataset:
        raise UsageError(f"--data '{args.data}' holds a {manifest['family']} dataset, not "
                         f"{args.dataset}.")
    cfg = cfg.for_dataset(arrays)
    config = {"command": command, "dataset": args.dataset, "level": args.level,
              "split": args.split,
              "episodes": args.episodes, "seed": args.seed, "agent": args.agent,
              "data": args.data, "dataset_sha256": manifest["npz_sha256"],
              "batch": args.batch, "encoder": args.encoder,
              **_model_paths(args, cfg),
              "params": params_over, "episode_config": dataclasses.asdict(cfg),
              **(extra or {})}
    claim_run_folder(args.out, config)
    n = args.episodes or manifest["num_episodes"]
    if models.geometric is None:
        cfg = dataclasses.replace(cfg, use_encoder=False)
    return cfg, C.make_params(params_over), arrays, n, enc_cfg, models, mesh


def _model_paths(args, cfg) -> dict:
    """The learned parts' checkpoint paths for config.json (only those the run uses: a run
    folder of the HSV feature keeps the config it had before these options existed)."""
    needs, out = cfg.needs(), {}
    if "visual" in needs:
        out["visual_encoder"] = getattr(args, "visual_encoder", None)
    if "semantic" in needs:
        out["semantic_model"] = getattr(args, "semantic_model", None)
    return out


def check_compile(args) -> None:
    """`--compile split` (`eval.chained`): one device and an agent that acts; with --devices
    unset it runs on one device."""
    if getattr(args, "compile", "whole") != "split":
        return
    if args.devices not in (None, 1):
        raise UsageError(f"--compile split runs on one device, got --devices {args.devices}; "
                         "leave --devices out or use --compile whole.")
    C.check_agent(args.agent)
    if EP.never_acts(args.agent):
        raise UsageError(f"--compile split: --agent {args.agent} never acts, so its episode "
                         "has no stages to split; use --compile whole.")
    args.devices = 1


SPLIT_MIN_CORES = 8  # the split compiles its stages side by side: it pays with many cores


def resolve_compile(args, mesh, platform: str | None = None, cores: int | None = None) -> str:
    """`--compile auto` (the default): `split` on a GPU (or other accelerator) host with
    `SPLIT_MIN_CORES` or more cores, one device and an agent that acts; `whole` otherwise
    (on one H100's 16-core host the split compiled cold in 38-47 s against 58-72 s and warm
    in 2.1 s against 4.4 s, session 26; on two CPU cores it compiles slower)."""
    how = getattr(args, "compile", "whole")
    if how != "auto":
        return how
    platform = jax.devices()[0].platform if platform is None else platform
    cores = (os.cpu_count() or 1) if cores is None else cores
    split = (platform != "cpu" and cores >= SPLIT_MIN_CORES and mesh.devices.size == 1
             and not EP.never_acts(args.agent))
    return "split" if split else "whole"


def episode_runner(how: str, cfg, mesh):
    """The program `cavr eval` runs: the whole episode program (on `mesh`: `per_device` when
    it has several devices) or, where `how` (`resolve_compile`'s) is split, its five stages
    (`eval.chained`), compiled as many at a time as the host has cores, up to five."""
    if how == "split":
        from eval.chained import STAGES, SplitProgram

        return SplitProgram(cfg, threads=min(len(STAGES), os.cpu_count() or 1))
    return sharding.on_mesh(EP.episode_program(cfg), mesh)  # no collectives


def run(args) -> int:
    check_compile(args)
    cfg, params, arrays, n, enc_cfg, models, mesh = prepare(args, "eval")
    part_dir = os.path.join(args.out, "partial")
    how = resolve_compile(args, mesh)
    program = episode_runner(how, cfg, mesh)
    pidx, pcount = multihost.initialize_from_env()
    num_batches = len(batches_of(n, args.batch))
    timing = run_batches(program, params, arrays, n, args.batch, args.seed, models,
                         part_dir, functools.partial(R.episode_rows, arrays),
                         desc=f"eval {args.agent}", place=sharding.placer(mesh),
                         batch_ids=multihost.host_batches(num_batches, pidx, pcount),
                         program_id=own_program_id(program, EP.episode_program, cfg))
    if not multihost.should_assemble(part_dir, num_batches, pidx, pcount):
        return 0
    all_rows = sorted(collect_rows(part_dir), key=lambda r: r["episode_id"])
    write_csv_atomic(os.path.join(args.out, "episodes.csv"), all_rows, R.COLUMNS)
    metrics = R.summarize(all_rows)
    metrics.update(R.execution_table(all_rows))
    metrics["eval/episodes"] = len(all_rows)
    metrics["eval/episodes_per_s"] = (timing["episodes_run"] / timing["run_s"]
                                      if timing["run_s"] > 0 else None)
    metrics["eval/compile_s"] = timing["compile_s"]
    metrics["eval/compile"] = how
    metrics["eval/device"] = str(jax.devices()[0].device_kind)
    metrics["eval/devices"] = int(mesh.devices.size)
    metrics["eval/encoder"] = None if enc_cfg is None else (args.encoder or "shipped default")
    write_json_atomic(os.path.join(args.out, "metrics.json"), metrics)
    level = "" if args.level == "standard" else f" ({args.level} level)"
    R.print_table(f"{args.agent} agent on {args.dataset}/{args.split}{level}, {len(all_rows)} episodes "
                f"-> {args.out}", metrics)
    R.print_execution(metrics)
    return 0
