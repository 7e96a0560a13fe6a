"""envs.batching.per_room: values unchanged, carries batched from the start under vmap."""

import jax
import jax.numpy as jnp
import numpy as np

from envs.batching import per_room


def test_per_room_keeps_values_and_dtypes():
    tree = {"z": jnp.zeros(3), "i": jnp.int32(4), "b": jnp.array([True, False])}
    out = per_room(tree, jnp.float32(jnp.nan))  # a NaN witness still returns the tree
    for k in tree:
        assert out[k].dtype == tree[k].dtype
        np.testing.assert_array_equal(out[k], tree[k])


def test_per_room_batches_constant_leaves_under_vmap():
    def run(x, mark):
        init = (jnp.zeros(()), jnp.int32(0))
        init = per_room(init, x) if mark else init

        def body(c, _):
            return (c[0] + x, c[1] + 1), None

        return jax.lax.scan(body, init, None, length=5)[0]

    xs = jnp.arange(4.0)
    marked = jax.vmap(lambda x: run(x, True))(xs)
    plain = jax.vmap(lambda x: run(x, False))(xs)
    np.testing.assert_array_equal(marked[0], plain[0])
    np.testing.assert_array_equal(marked[0], 5 * xs)
    np.testing.assert_array_equal(marked[1], plain[1])

    def carry_shapes(mark):
        jaxpr = jax.make_jaxpr(jax.vmap(lambda x: run(x, mark)))(xs)
        scan = next(e for e in jaxpr.eqns if e.primitive.name == "scan")
        return [a.shape for a in scan.params["jaxpr"].in_avals[scan.params["num_consts"]:][:2]]

    assert carry_shapes(True) == [(4,), (4,)]
    assert carry_shapes(False) == [(4,), ()]  # unmarked: the counter stays shared
