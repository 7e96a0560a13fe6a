"""The project's one atomic write: a temporary name beside the target, then a rename.

Every file cavr-jax writes (results, datasets, checkpoints' metadata, training state) goes
through `write_atomic`, so a killed process never leaves a half-written file under the
final name. The temporary name is unique per host and process (`temp_name`: hosts may
share a run folder); `eval.jobs.files.remove_stale_temps` cleans those of dead processes.
It lives in `cavr_jax` (the package every other one may import) and uses only the standard
library.
"""

from __future__ import annotations

import json
import os
import socket
from typing import Any, BinaryIO, Callable


def temp_name(path: str | os.PathLike) -> str:
    """A temporary name next to `path`, unique per host and process."""
    return f"{os.fspath(path)}.{socket.gethostname()}-{os.getpid()}.tmp"


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], Any]) -> None:
    """Calls `write(file)` on a temporary file beside `path` (opened "wb"), then renames it
    to `path`; on any error the temporary file is removed and the error propagates."""
    path = os.fspath(path)
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except FileNotFoundError:
            pass
        raise


def write_bytes_atomic(path: str | os.PathLike, payload: bytes) -> None:
    write_atomic(path, lambda fh: fh.write(payload))


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    """`obj` as JSON (sorted keys, a final newline)."""
    write_bytes_atomic(path, (json.dumps(obj, indent=indent, sort_keys=True) + "\n").encode())
