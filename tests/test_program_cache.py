"""eval.jobs.program_cache: the key, the exported program's round trip and the fallbacks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval.jobs import program_cache as PC


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CAVR_CACHE", str(tmp_path))
    monkeypatch.delenv("CAVR_PROGRAM_CACHE", raising=False)
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))
    yield tmp_path / "jax-programs"
    jax.config.update("jax_compilation_cache_dir", before)


@dataclasses.dataclass(frozen=True)
class Scale:
    factor: float


@jax.tree_util.register_pytree_node_class
class Model:
    """A pytree whose static node data holds a NumPy array, as MJX's Model does."""

    def __init__(self, weights, table):
        self.weights, self.table = weights, table

    def tree_flatten(self):
        return (self.weights,), tuple(self.table.tolist())

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0], np.asarray(aux))


def program_for(scale: Scale):
    def program(x, model):
        return {"y": jnp.sin(x) * scale.factor + model.weights.sum() * model.table.sum(),
                "n": jnp.cumsum(x)}

    return jax.jit(program)


def inputs(table=(1.0, 2.0), n=5):
    return (jnp.linspace(0.0, 1.0, n), Model(jnp.ones(3), np.asarray(table)))


def test_key_follows_everything_the_program_depends_on():
    base = PC.program_key(("p", Scale(2.0)), inputs())
    assert base == PC.program_key(("p", Scale(2.0)), inputs())
    assert base != PC.program_key(("p", Scale(3.0)), inputs())  # static config
    assert base != PC.program_key(("q", Scale(2.0)), inputs())  # another factory
    assert base != PC.program_key(("p", Scale(2.0)), inputs(table=(1.0, 2.5)))  # static data
    assert base != PC.program_key(("p", Scale(2.0)), inputs(n=6))  # shapes
    x, m = inputs()
    assert base != PC.program_key(("p", Scale(2.0)), (x.astype(jnp.float16), m))  # dtypes
    a = np.arange(4.0)
    assert PC.describe(a) == PC.describe(a.copy()) != PC.describe(a + 1)
    with pytest.raises(PC.Uncacheable):
        PC.describe(object())


def test_second_compile_loads_the_lowered_program(cache):
    program = program_for(Scale(2.0))
    want = program(*inputs())
    first, how = PC.compile_cached(program, inputs(), ("p", Scale(2.0)))
    assert how == "exported" and len(list(cache.iterdir())) == 1
    second, how = PC.compile_cached(program, inputs(), ("p", Scale(2.0)))
    assert how == "loaded"
    for got in (first(*inputs()), second(*inputs())):
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))
    # other static data is another program, not a wrong hit
    other, how = PC.compile_cached(program, inputs(table=(5.0, 5.0)), ("p", Scale(2.0)))
    assert how == "exported" and len(list(cache.iterdir())) == 2
    np.testing.assert_array_equal(np.asarray(other(*inputs(table=(5.0, 5.0)))["y"]),
                                  np.asarray(program(*inputs(table=(5.0, 5.0)))["y"]))


def test_damaged_file_is_exported_again(cache):
    program = program_for(Scale(1.0))
    PC.compile_cached(program, inputs(), ("p", Scale(1.0)))
    [path] = cache.iterdir()
    path.write_bytes(b"not a program")
    compiled, how = PC.compile_cached(program, inputs(), ("p", Scale(1.0)))
    assert how == "exported" and path.stat().st_size > 100
    np.testing.assert_array_equal(np.asarray(compiled(*inputs())["n"]),
                                  np.asarray(program(*inputs())["n"]))


def test_falls_back_to_the_ordinary_compile(cache, monkeypatch):
    program = program_for(Scale(1.0))
    _, how = PC.compile_cached(program, inputs(), None)  # no id: not kept
    assert how is None
    _, how = PC.compile_cached(program, inputs(), ("p", object()))  # no stable description
    assert how is None
    monkeypatch.setenv("CAVR_PROGRAM_CACHE", "0")
    compiled, how = PC.compile_cached(program, inputs(), ("p", Scale(1.0)))
    assert how is None and not cache.exists()
    np.testing.assert_array_equal(np.asarray(compiled(*inputs())["y"]),
                                  np.asarray(program(*inputs())["y"]))


def test_own_program_id_names_only_the_factorys_own_program():
    import functools

    @functools.lru_cache(maxsize=None)
    def factory(cfg):
        return jax.jit(lambda x: x * cfg.factor)

    cfg = Scale(2.0)
    assert PC.own_program_id(factory(cfg), factory, cfg) == ("factory", cfg)
    assert PC.own_program_id(jax.jit(factory(cfg)), factory, cfg) is None  # a wrapper


def test_plain_keeps_the_leaves_in_order_in_a_serializable_structure():
    """`eval.chained.plain`: custom nodes (a NamedTuple, a registered class) become the tuple
    of their leaves, dicts, tuples, lists and None stay; the leaves and their order are the
    tree's, and `jax.export` serializes a function returning it (the split's stage outputs)."""
    from typing import NamedTuple

    from eval.chained import plain

    class Pair(NamedTuple):
        a: jax.Array
        b: jax.Array

    tree = ({"z": Pair(jnp.ones(2), jnp.zeros(3)), "a": None},
            [Model(jnp.arange(4.0), np.arange(2)), jnp.float32(5.0)])
    out = plain(tree)
    assert type(out[0]) is dict and out[0]["a"] is None and type(out[1]) is list
    assert type(out[0]["z"]) is tuple and type(out[1][0]) is tuple
    assert all(x is y for x, y in zip(jax.tree.leaves(out), jax.tree.leaves(tree)))
    assert len(jax.tree.leaves(out)) == len(jax.tree.leaves(tree)) == 4
    leaves = jax.tree.leaves(tree)
    exp = PC.export_flat(lambda *xs: plain(jax.tree.unflatten(jax.tree.structure(tree), xs)),
                         leaves)
    back = jax.export.deserialize(bytearray(exp.serialize()))
    got = back.call(*leaves)
    assert jax.tree.structure(got) == jax.tree.structure(out)
    for x, y in zip(jax.tree.leaves(got), leaves):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
