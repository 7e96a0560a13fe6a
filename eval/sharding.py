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
