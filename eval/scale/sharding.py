"""The rooms axis over devices: a `Mesh` over a `rooms` axis and `NamedSharding` placement.

`placer(devices)` returns a function that puts an episode program's inputs
`(params, tasks, encoder_params, keys)` on a mesh of the first `devices` local devices: the
tasks and keys split along their leading (rooms) axis, the parameters and the encoder
replicated. `jax.jit` then runs the one program SPMD over the mesh and the outputs come back
sharded the same way; `np.asarray` gathers them once per batch.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from eval.errors import UsageError

AXIS = "rooms"


def local_device_count() -> int:
    return jax.local_device_count()


def rooms_mesh(devices: int | None = None) -> Mesh:
    """A 1-D mesh named `rooms` over the first `devices` local devices (None: all)."""
    avail = jax.local_devices()
    n = len(avail) if devices is None else devices
    if not 1 <= n <= len(avail):
        raise UsageError(f"--devices must be between 1 and {len(avail)} (the local "
                         f"{avail[0].platform} devices), got {n}.")
    return Mesh(np.asarray(avail[:n]), (AXIS,))


def devices_for(batch: int, devices: int | None) -> int:
    """`devices` if given, else the most local devices that divide `batch` evenly."""
    if devices is not None:
        return devices
    n = jax.local_device_count()
    return max(d for d in range(1, n + 1) if batch % d == 0)


def batch_mesh(batch: int, devices: int | None) -> Mesh:
    """The `rooms` mesh a run of `batch` rooms per call uses (`devices_for`), checked."""
    mesh = rooms_mesh(devices_for(batch, devices))
    check_batch(batch, mesh)
    return mesh


def check_batch(batch: int, mesh: Mesh) -> None:
    n = mesh.devices.size
    if batch % n:
        raise UsageError(f"--batch {batch} must be a multiple of the {n} devices it is "
                         "sharded over.")


def placer(mesh: Mesh, rooms_axis_of_params: bool = False):
    """place((params, tasks, encoder_params, keys)) -> the same, on `mesh`."""
    rooms = NamedSharding(mesh, P(AXIS))
    replicated = NamedSharding(mesh, P())

    def place(inputs):
        params, tasks, enc, keys = inputs
        put_rep = lambda t: jax.device_put(t, replicated)  # noqa: E731
        put_rooms = lambda t: jax.device_put(t, rooms)  # noqa: E731
        return (jax.tree.map(put_rooms if rooms_axis_of_params else put_rep, params),
                jax.tree.map(put_rooms, tasks),
                None if enc is None else jax.tree.map(put_rep, enc),
                put_rooms(keys))

    return place


def sweep_placer(mesh: Mesh, shard_values: bool = False):
    """place((points, tasks, encoder_params, keys)) -> the same, on `mesh`, for
    `episode.sweep_program` (parameter points, `episode.sweep_points`, vmapped outside, rooms
    inside).

    By default the rooms (tasks and keys, leading axis) are split over the mesh and the points
    replicated; with `shard_values` the points are split and the rooms replicated (then the
    number of values must be a multiple of the devices). Outputs are (V, B) either way."""
    rep = NamedSharding(mesh, P())
    split = NamedSharding(mesh, P(AXIS))
    if shard_values:
        n = mesh.devices.size
        put_room, put_val = rep, split
    else:
        n, put_room, put_val = None, split, rep

    def place(inputs):
        points, tasks, enc, keys = inputs
        v = len(jax.tree.leaves(points)[0])
        if n is not None and v % n:
            raise UsageError(f"{v} sweep values cannot be split over {n} devices; "
                             "give a multiple of the device count or shard the rooms.")
        put = lambda s: (lambda t: jax.device_put(t, s))  # noqa: E731
        return (jax.tree.map(put(put_val), points), jax.tree.map(put(put_room), tasks),
                None if enc is None else jax.tree.map(put(rep), enc),
                jax.device_put(keys, put_room))

    return place


def mesh_devices(out) -> set:
    """The devices an output tree's arrays live on (for checking that a run was sharded)."""
    devs = set()
    for leaf in jax.tree.leaves(out):
        devs |= set(leaf.sharding.device_set)
    return devs


def peak_bytes(devices) -> int | None:
    """Largest `peak_bytes_in_use` over `devices` (None where the backend keeps no stats,
    e.g. the CPU). The peak is since process start: a later, smaller run on the same device
    does not lower it."""
    peaks = []
    for d in devices:
        try:
            stats = d.memory_stats()
        except Exception:  # noqa: BLE001 - backends without allocator stats
            stats = None
        if stats and "peak_bytes_in_use" in stats:
            peaks.append(int(stats["peak_bytes_in_use"]))
    return max(peaks) if peaks else None


class _PerDevice:
    """`jit(shard_map(program))` that first traces `program` once without a mesh (see
    `per_device`); has the jitted function's `__call__` and `lower`."""

    def __init__(self, program, mesh: Mesh, packed: bool = False):
        in_specs = (P(), P(AXIS), P(), P(AXIS))
        out_specs = P(None, AXIS) if packed else P(AXIS)
        self.program, self.mesh, self.warm = program, mesh, False
        self.fn = jax.jit(jax.shard_map(program, mesh=mesh, in_specs=in_specs,
                                        out_specs=out_specs, check_vma=False))

    def _warm_up(self, args) -> None:
        # Trace-time caches (e.g. the MJX template, built under ensure_compile_time_eval on
        # first use) must not be filled inside the shard_map trace: arrays made there carry
        # the mesh and then clash with the manual axes. One mesh-less abstract trace fills
        # them first.
        if not self.warm:
            structs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), args)
            jax.eval_shape(self.program, *structs)
            self.warm = True

    def lower(self, *args):
        self._warm_up(args)
        return self.fn.lower(*args)

    def __call__(self, *args):
        self._warm_up(args)
        return self.fn(*args)


def per_device(program, mesh: Mesh, packed: bool = False) -> _PerDevice:
    """The program run independently on each device of `mesh` (`jax.shard_map`): each device
    vmaps over its own rooms, and nothing is communicated.

    Under plain `jit` with sharded inputs (what `placer` alone gives), XLA's SPMD partitioner
    splits the rooms too, but it inserts collectives: an all-reduce per iteration of every
    vmapped `while_loop` (the loop runs until the rooms of *all* devices are done) and
    all-gathers around `top_k` (MJX collision, the encoder's sampling), where each device then
    works on every room. Here each device's loops stop with its own rooms and `top_k` stays
    local; per room the arithmetic is the same (bitwise equal results on the CPU). `program`
    is `episode_program(cfg)` (or any function of its signature); with `packed`,
    `sweep_program(cfg)` (the same signature, outputs (V, B)). Inputs placed with `placer` /
    `sweep_placer(mesh)` (rooms split), outputs sharded along the rooms axis."""
    return _PerDevice(program, mesh, packed)


def on_mesh(program, mesh: Mesh | None, packed: bool = False):
    """`program` as a run on `mesh` executes it: `per_device` when the mesh has several
    devices, else unchanged (one device, or no mesh)."""
    if mesh is not None and mesh.devices.size > 1:
        return per_device(program, mesh, packed=packed)
    return program
