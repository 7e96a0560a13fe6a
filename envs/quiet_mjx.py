"""`mujoco.mjx`, imported once with its optional-backend notices silenced.

MJX prints "Failed to import warp" to stdout when the optional Warp backend is absent, which
would corrupt machine-readable output (`cavr dataset-stats --json`, `cavr bench ... --json`)
and clutter every command. Import `mjx` from here; later imports reuse the loaded module.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
