"""XLA's optimisation passes for the few test programs that run long enough to repay them.

The suite turns them off (tests/conftest.py): most test programs are tiny, and compile in
about half the time without them. A program that runs many steps over many rooms runs
several times faster with them, for more than they cost to compile. (The while-loop passes
the suite skips through XLA_FLAGS, `cli_helpers.SKIPPED_XLA_PASSES`, stay skipped in-process:
XLA reads its flags once, when the backend starts.)"""

import contextlib

import jax


@contextlib.contextmanager
def xla_optimised():
    """Compiles the programs first called inside this block with XLA's optimisations on."""
    before = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)
