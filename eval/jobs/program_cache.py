"""Exported episode programs on disk, so that a warm run skips tracing and lowering.

JAX's persistent compilation cache (`$CAVR_CACHE/jax`) saves XLA's compile, but a run still
traces and lowers the episode program before it can look the compile up: 16.9 s (trace 13.7,
lower 3.2) of the 26 s a cached quick `cavr eval` spent compiling on the 2-core CPU in
session 20. Here the lowered program
is kept too, as a `jax.export` serialization (a flatbuffer, not a pickle) in
`programs_dir()` (`$CAVR_CACHE/jax-programs`), and a later run with the same key deserializes it and compiles it
(from XLA's cache) without tracing.

The key is everything the lowered program is a function of, as JAX's own jit cache sees it:
the caller's `program_id` (the factory's name and its static config, e.g. `("episode_program",
EpisodeConfig(...))`; the programs are `lru_cache`d on exactly these), the inputs' tree
structure with its static node data (MJX models keep NumPy arrays there: hashed by content),
each leaf's shape, dtype and weak type, the files of the packages that build the program
(`cavr_jax`, `envs`, `eval`: code and data), the JAX and jaxlib versions, the backend and
device kind, and the JAX settings that change lowering. Static data that cannot be given a
stable description (an object whose repr is an address) makes the program uncacheable: it
is then traced as before. So is any failure to export, serialize or load (a Pallas kernel
whose custom call JAX will not serialize, a damaged file): the fallback is the ordinary
`jit(...).lower(...).compile()`, never an error.

Only single-device inputs are exported; sharded runs trace as before.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from eval.jobs.files import write_bytes_atomic

FORMAT = "cavr-program-1"
SOURCE_PACKAGES = ("cavr_jax", "envs", "eval")
# Custom calls of Pallas' GPU kernels (pallas-shade): JAX does not promise they stay
# stable across versions, which does not matter here (the key holds the versions).
ALLOWED_CUSTOM_CALLS = ("__gpu$xla.gpu.triton", "triton_kernel_call_ffi",
                        "triton_kernel_call", "mosaic_gpu", "mosaic_gpu_v2")
LOWERING_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision",
                     "jax_default_prng_impl", "jax_threefry_partitionable",
                     "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion")


class Uncacheable(Exception):
    """The program's static data has no stable description."""


_SOURCE_DIGEST: str | None = None


def source_digest() -> str:
    """sha256 over the files (path and bytes) of `SOURCE_PACKAGES`, `__pycache__` aside."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        root = Path(__file__).resolve().parents[2]
        h = hashlib.sha256()
        for pkg in SOURCE_PACKAGES:
            for path in sorted((root / pkg).rglob("*")):
                if path.is_file() and "__pycache__" not in path.parts:
                    h.update(str(path.relative_to(root)).encode() + b"\0")
                    h.update(path.read_bytes() + b"\0")
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


def describe(value: Any) -> str:
    """A stable text for static node data (Uncacheable when there is none)."""
    if isinstance(value, np.ndarray):
        data = np.ascontiguousarray(value)
        return f"ndarray({data.dtype},{data.shape},{hashlib.sha256(data.tobytes()).hexdigest()})"
    if hasattr(value, "array") and isinstance(value.array, np.ndarray):  # MJX's hash wrapper
        return describe(value.array)
    if isinstance(value, (tuple, list)):
        return type(value).__name__ + "(" + ",".join(describe(v) for v in value) + ")"
    if isinstance(value, dict):
        return "dict(" + ",".join(f"{describe(k)}:{describe(v)}" for k, v in
                                  sorted(value.items(), key=lambda kv: repr(kv[0]))) + ")"
    if value is None or isinstance(value, (bool, int, float, str, bytes, np.dtype,
                                          np.generic, type)):
        return repr(value)
    text = repr(value)
    if " at 0x" in text or " object at " in text:
        raise Uncacheable(f"no stable description of a {type(value).__name__}")
    return text


def describe_tree(treedef) -> str:
    """The tree structure with every node's type and static data."""
    if treedef.num_nodes == 1 and treedef.num_leaves == 1:
        return "*"
    data = treedef.node_data()
    head = "?" if data is None else f"{data[0].__module__}.{data[0].__qualname__}" \
        f"[{describe(data[1])}]"
    return head + "(" + ",".join(describe_tree(c) for c in treedef.children()) + ")"


def program_key(program_id: tuple, inputs: tuple) -> str:
    """The sha256 key of the lowered program `program(*inputs)` (module docstring)."""
    leaves, treedef = jax.tree.flatten(inputs)
    dev = jax.devices()[0]
    parts = [FORMAT, describe(program_id), describe_tree(treedef), source_digest(),
             jax.__version__, _jaxlib_version(), dev.platform, dev.device_kind,
             describe({k: str(getattr(jax.config, k, None)) for k in LOWERING_SETTINGS})]
    parts += [f"{x.dtype}{tuple(x.shape)}w{int(x.weak_type)}" for x in leaves]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _jaxlib_version() -> str:
    try:
        import jaxlib

        return jaxlib.__version__
    except (ImportError, AttributeError):
        return ""


def single_device(leaves) -> bool:
    """Whether every leaf is a `jax.Array` on one and the same single device."""
    devices = set()
    for x in leaves:
        if not isinstance(x, jax.Array) or len(x.sharding.device_set) != 1:
            return False
        devices |= x.sharding.device_set
    return len(devices) <= 1


def program_path(program_id: tuple, inputs: tuple) -> Path:
    """Where the exported program of `program_id` for `inputs` is kept (Uncacheable when the
    inputs' static data has no stable description)."""
    return programs_dir() / (program_key(program_id, inputs) + ".jaxexport")


def export_flat(flat: Callable, leaves) -> jax.export.Exported:
    """`jax.export` of `flat(*leaves)` (leaves: arrays or `jax.ShapeDtypeStruct`s), with the
    Pallas custom calls allowed."""
    checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in ALLOWED_CUSTOM_CALLS]
    return jax.export.export(jax.jit(flat), disabled_checks=checks)(*leaves)


def load_exported(path: Path):
    """The exported program kept at `path`, or None (absent, damaged or foreign)."""
    if not path.is_file():
        return None
    try:
        return jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # noqa: BLE001 - a damaged or foreign file: export again
        return None


def save_exported(path: Path, exported) -> str:
    """Serializes `exported` to `path` (atomically): "exported", or "exported, not kept" when
    the cache cannot be written (used this once)."""
    t0 = time.perf_counter()
    blob = exported.serialize()
    note(f"serialized in {time.perf_counter() - t0:.1f} s")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(str(path), bytes(blob))
    except OSError as err:  # a read-only cache: used this once, not kept
        note(f"not written: {err}")
        return "exported, not kept"
    return "exported"


def load_or_export(paths: dict, export: Callable[[], dict]) -> tuple[dict, str]:
    """`({name: Exported}, how)`: every program loaded from its path in `paths` ("loaded"),
    or, if any is absent or damaged, all of `export()`'s, saved to their paths ("exported",
    or "exported, not kept" where one could not be written). `export`'s errors, and
    serialization's, propagate."""
    exported = {k: load_exported(p) for k, p in paths.items()}
    if all(e is not None for e in exported.values()):
        return exported, "loaded"
    exported = export()
    kept = [save_exported(p, exported[k]) for k, p in paths.items()]
    return exported, "exported" if all(k == "exported" for k in kept) else "exported, not kept"


def compile_cached(program: Callable, inputs: tuple, program_id: tuple | None):
    """`(compiled, how)`: `compiled(*inputs)` runs `program`; `how` is "loaded" (the lowered
    program came from `programs_dir()`), "exported" (traced, lowered and saved there) or
    None (not cacheable here: compiled the ordinary way). Only `program_id` and `inputs`
    enter the key (`program_key`), so `program` must be the factory's own for that id."""
    leaves, treedef = jax.tree.flatten(inputs)
    if program_id is None or not cache_enabled() or not single_device(leaves):
        return program.lower(*inputs).compile(), None
    try:
        path = program_path(program_id, inputs)
    except Uncacheable as err:
        note(f"not kept: {err}")
        return program.lower(*inputs).compile(), None

    def export():
        t0 = time.perf_counter()
        out = export_flat(lambda *xs: program(*jax.tree.unflatten(treedef, xs)), leaves)
        note(f"exported in {time.perf_counter() - t0:.1f} s")
        return {"program": out}

    try:
        exported, how = load_or_export({"program": path}, export)
    except Exception as err:  # noqa: BLE001 - not exportable (a custom call?): as before
        note(f"not exported: {type(err).__name__}: {str(err)[:300]}")
        return program.lower(*inputs).compile(), None
    exported = exported["program"]
    try:
        t0 = time.perf_counter()
        lowered = jax.jit(exported.call).lower(*leaves)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        note(f"{how}: lowered in {t1 - t0:.1f} s, compiled in {time.perf_counter() - t1:.1f} s")
    except Exception as err:  # noqa: BLE001 - whatever went wrong: the ordinary way
        note(f"the exported program did not compile: {type(err).__name__}: {str(err)[:300]}")
        path.unlink(missing_ok=True)
        return program.lower(*inputs).compile(), None
    return (lambda *args: compiled(*jax.tree.leaves(args))), how


def own_program_id(program: Callable, factory: Callable, cfg) -> tuple | None:
    """`compile_cached`'s program_id for `program`: `(factory's name, cfg)` when `program` is
    the (lru_cached) `factory(cfg)` itself, None for anything else (a sharded wrapper, which
    is not kept on disk)."""
    return (factory.__name__, cfg) if program is factory(cfg) else None


def programs_dir() -> Path:
    """Beside JAX's compilation cache, named after it (`$CAVR_CACHE/jax-programs` by
    default): the two caches come and go together."""
    return Path(str(jax.config.jax_compilation_cache_dir).rstrip("/\\") + "-programs")


def note(text: str) -> None:
    """A line on stderr when `CAVR_PROGRAM_CACHE=debug` says why a program was not kept."""
    if os.environ.get("CAVR_PROGRAM_CACHE") == "debug":
        print(f"program cache: {text}", file=sys.stderr)


def cache_enabled() -> bool:
    return bool(jax.config.jax_compilation_cache_dir) and os.environ.get(
        "CAVR_PROGRAM_CACHE", "1") != "0"
