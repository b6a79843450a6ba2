"""Imports ``mujoco.mjx`` quietly.

MJX 3.17 prints "Failed to import warp" to stdout when the optional Warp backend is absent, which
would corrupt machine-readable output such as ``--json``. Import MJX from here instead.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

__all__ = ["mjx"]
