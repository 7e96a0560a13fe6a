"""How much device memory an episode program needs per room, and the check that it fits,
made before anything is generated, compiled or run.

Per room, the sum of
- the agent's state, exact (`jax.eval_shape` of the agent's `init`: the kept walkthrough
  frames, `cavr_jax.agent.walk_frames_bytes`, the maps, the diff-cloud, the executor);
- the per-step working set of rendering and perception, `PIXEL_BYTES` a camera pixel;
- planning's pair matrices (DBSCAN's neighbour matrix of each diff-cloud part),
  `PAIR_BYTES` a pair of the capacity;
- the map-sized temporaries of mapping and path planning, `MAP_CELL_BYTES` a map cell.
The three rates are upper figures fitted to XLA's buffer sizes of the compiled program
(`memory_analysis()` in `cavr bench episode`; the figures in docs/PERFORMANCE.md). A setting
that cannot fit gets one sentence naming it (`UsageError`), exit status 2.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from eval.errors import UsageError

PIXEL_BYTES = 400  # per camera pixel: rays, hits, shading, back-projection
PAIR_BYTES = 16  # per pair of diff-cloud capacity: distances and adjacency, both parts
MAP_CELL_BYTES = 32  # per 5 cm map cell: map updates, the planner's sweeps
HEADROOM = 0.8  # of the device's memory a batch may plan to use


def tree_bytes(tree) -> int:
    """Bytes of the arrays (or shape structs) of a pytree."""
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(tree)))


def room_bytes(cfg, fields_bytes: int = 0) -> dict:
    """The estimate for one room of episode config `cfg` (`eval.episode.EpisodeConfig`), in
    bytes: {"agent_state", "walk_frames" (part of the state), "step_working_set",
    "plan_working_set", "map_working_set", "room_fields", "total"}."""
    from cavr_jax.agent import walk_frames_bytes

    agent = cfg.make_agent()
    state = jax.eval_shape(agent.init, jax.ShapeDtypeStruct((2,), np.uint32))
    x = cfg.explore()
    out = {"agent_state": tree_bytes(state), "walk_frames": walk_frames_bytes(x),
           "step_working_set": PIXEL_BYTES * cfg.resolution ** 2,
           "plan_working_set": PAIR_BYTES * cfg.diff_capacity ** 2,
           "map_working_set": MAP_CELL_BYTES * int(np.prod(x.map.shape)),
           "room_fields": int(fields_bytes)}
    out["total"] = sum(v for k, v in out.items() if k not in ("walk_frames", "total"))
    return out


def device_memory() -> tuple[int, str]:
    """(bytes, what) the first local device can hold: the allocator's limit on a GPU, the
    machine's physical memory on the CPU."""
    dev = jax.local_devices()[0]
    try:
        limit = (dev.memory_stats() or {}).get("bytes_limit")
    except Exception:  # noqa: BLE001 - the CPU client has no memory_stats
        limit = None
    if limit:
        return int(limit), f"the {dev.device_kind}'s {limit / 2**30:.0f} GiB"
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return int(total), f"this machine's {total / 2**30:.0f} GiB"


def _size(b: float) -> str:
    for unit, f in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if b >= f:
            return f"{b / f:.1f} {unit}"
    return f"{b / 1e3:.0f} kB"


def check_fits(cfg, rooms_per_device: int, fields_bytes: int = 0) -> dict:
    """The estimate (`room_bytes`), or `UsageError` when `rooms_per_device` rooms of it do
    not fit `HEADROOM` of the device's memory."""
    est = room_bytes(cfg, fields_bytes)
    have, what = device_memory()
    need = est["total"] * rooms_per_device
    if need > HEADROOM * have:
        raise UsageError(
            f"resolution={cfg.resolution} with frame_stride={cfg.frame_stride} needs about "
            f"{_size(est['total'])} a room ({_size(need)} for {rooms_per_device} rooms a "
            f"device, of which the kept walkthrough frames {_size(est['walk_frames'])} a "
            f"room), more than {HEADROOM:.0%} of {what}; lower resolution, raise "
            f"frame_stride or use a smaller --batch.")
    return est
