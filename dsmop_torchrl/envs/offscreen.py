"""Quiet offscreen rendering: pygame's SDL video init prints "XDG_RUNTIME_DIR is invalid or not set in
the environment." on headless machines (CI, containers, ssh sessions) where that variable is unset.

:func:`quiet_offscreen_rendering` points ``XDG_RUNTIME_DIR`` at a private temporary directory (mode
0700, removed at exit) when it is unset or empty; a value the user set is left alone. Call it before
the first ``render()`` of an env made with ``render_mode="rgb_array"`` (SDL reads the variable when
pygame's display is initialised). ``SDL_VIDEODRIVER=dummy`` would silence it too, but highway-env
then stops drawing (``EnvViewer.enabled`` is False), so it is not used.

Examples:
    >>> import os
    >>> path = quiet_offscreen_rendering()
    >>> os.environ["XDG_RUNTIME_DIR"] == path and os.path.isdir(path)
    True
"""
from __future__ import annotations

import atexit
import os
import shutil
import tempfile

_PRIVATE_DIR: str | None = None


def quiet_offscreen_rendering() -> str:
    """Set ``XDG_RUNTIME_DIR`` to a private temporary directory if it is unset or empty; return its value."""
    global _PRIVATE_DIR
    current = os.environ.get("XDG_RUNTIME_DIR")
    if current:
        return current
    if _PRIVATE_DIR is None or not os.path.isdir(_PRIVATE_DIR):
        _PRIVATE_DIR = tempfile.mkdtemp(prefix="dsmop-xdg-runtime-")  # mode 0700, as SDL expects
        atexit.register(shutil.rmtree, _PRIVATE_DIR, True)
    os.environ["XDG_RUNTIME_DIR"] = _PRIVATE_DIR
    return _PRIVATE_DIR
