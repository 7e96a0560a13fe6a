"""Run files: the cache folder, and the clean-up of temporary files a killed run left.

The atomic write itself is `cavr_jax.atomic` (the one for the whole project)."""

from __future__ import annotations

import os
import re
import socket

from cavr_jax.atomic import temp_name, write_atomic, write_bytes_atomic, write_json_atomic

__all__ = ["cache_dir", "remove_stale_temps", "temp_name", "write_atomic", "write_bytes_atomic",
           "write_json_atomic"]


def cache_dir() -> str:
    """Where generated datasets and compiled programs are kept: ``$CAVR_CACHE``, default
    ``~/.cache/cavr``."""
    return os.environ.get("CAVR_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "cavr"))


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
