"""Atomic result files: write to a temporary name, then rename."""

from __future__ import annotations

import json
import os
import re
import socket


def cache_dir() -> str:
    """Where generated datasets and compiled programs are kept: ``$CAVR_CACHE``, default
    ``~/.cache/cavr``."""
    return os.environ.get("CAVR_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "cavr"))


def temp_name(path: str) -> str:
    """A temporary name next to `path`, unique per host and process (hosts may share a run
    folder)."""
    return f"{path}.{socket.gethostname()}-{os.getpid()}.tmp"


def remove_stale_temps(folder: str) -> list[str]:
    """Removes this host's temporary files in `folder` whose writing process is gone (a run
    killed while it wrote a result); returns their paths. Other hosts' files are left alone
    (their processes cannot be checked from here)."""
    suffix = re.compile(rf"\.{re.escape(socket.gethostname())}-(\d+)\.tmp$")
    removed = []
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return removed
    for name in names:
        m = suffix.search(name)
        if m is None or _alive(int(m.group(1))):
            continue
        path = os.path.join(folder, name)
        try:
            os.remove(path)
            removed.append(path)
        except FileNotFoundError:
            pass
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def write_bytes_atomic(path: str, payload: bytes) -> None:
    tmp = temp_name(path)
    with open(tmp, "wb") as fh:
        fh.write(payload)
    os.replace(tmp, path)


def write_json_atomic(path: str, obj, indent: int = 2) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=indent, sort_keys=True) + "\n").encode())
