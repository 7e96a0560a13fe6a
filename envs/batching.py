"""Scan carries under `vmap`: start them per-room so JAX batches a scan's body once."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def per_room(tree, witness):
    """`tree` with every leaf marked as varying over the vmapped rooms, like `witness`.

    A `lax.scan` under `vmap` whose initial carry holds room-independent leaves (zeros,
    constants) that its body makes per-room is batched two or more times: JAX re-batches the
    body, nested scans included, until the set of batched carry leaves stops changing.
    Marking the carry up front makes it once, which shortens the trace of the episode
    program. `where(p, x, x)` is `x`: a no-op outside `vmap`, and XLA drops the select.
    """
    same = jnp.ravel(witness)[0] == jnp.ravel(witness)[0]
    return jax.tree.map(lambda x: jnp.where(same, x, x), tree)
