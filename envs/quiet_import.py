"""mujoco-mjx prints "Failed to import warp: ..." on import when the optional NVIDIA Warp
backend is not installed: a line that reads like an error but means nothing for us (MJX's
JAX backend needs no Warp). Import it with exactly those lines dropped; anything else it
prints still reaches stdout."""

import contextlib
import io
import re
import sys

_WARP_MISSING = re.compile(r"^Failed to import (mujoco_)?warp: No module named '(warp|mujoco_warp)[\w.]*'$")


def import_mjx_quietly() -> None:
    if "mujoco.mjx" in sys.modules:
        return
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        import mujoco.mjx  # noqa: F401
    kept = [line for line in captured.getvalue().splitlines() if not _WARP_MISSING.match(line)]
    if kept:
        print("\n".join(kept))
