"""Atomic result files: write to a temporary name, then rename."""

from __future__ import annotations

import json
import os
import socket


def cache_dir() -> str:
    """Where generated datasets and compiled programs are kept: ``$CAVR_CACHE``, default
    ``~/.cache/cavr``."""
    return os.environ.get("CAVR_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "cavr"))


def temp_name(path: str) -> str:
    """A temporary name next to `path`, unique per host and process (hosts may share a run
    folder)."""
    return f"{path}.{socket.gethostname()}-{os.getpid()}.tmp"


def write_bytes_atomic(path: str, payload: bytes) -> None:
    tmp = temp_name(path)
    with open(tmp, "wb") as fh:
        fh.write(payload)
    os.replace(tmp, path)


def write_json_atomic(path: str, obj, indent: int = 2) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=indent, sort_keys=True) + "\n").encode())
