"""A writable numba cache directory, chosen before numba is first imported.

viik's kernels are compiled with ``@njit(cache=True)``, and numba refuses to even define
such a function (``RuntimeError: cannot cache function ...: no locator available``) when
no cache directory it may write exists: the case of a container with a read-only root
filesystem (Kubernetes ``readOnlyRootFilesystem``, ``docker run --read-only``). Then the
cache moves to the temporary directory (an ``emptyDir`` or ``--tmpfs /tmp``), seeded from the
configured one where that exists but is read-only (the image's prebuilt cache), so start-up
still skips the compilation.

Example:
    >>> import os, tempfile
    >>> env = {"NUMBA_CACHE_DIR": tempfile.gettempdir()}
    >>> choose_cache_dir(env) == tempfile.gettempdir()
    True
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import MutableMapping
from pathlib import Path

__all__ = ["choose_cache_dir"]


def _writable(path: Path) -> bool:
    return path.is_dir() and os.access(path, os.W_OK | os.X_OK)


def choose_cache_dir(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Set ``NUMBA_CACHE_DIR`` in ``environ`` (default ``os.environ``) to a writable directory
    when the configured one, or numba's default next to the sources, is not; return it (None:
    numba's default is writable and left alone)."""
    environ = os.environ if environ is None else environ
    configured = environ.get("NUMBA_CACHE_DIR")
    if configured:
        if _writable(Path(configured)):
            return configured
    elif _writable(Path(__file__).parent):
        return None
    target = Path(tempfile.gettempdir()) / "viik-numba-cache"
    try:
        if configured and Path(configured).is_dir():
            shutil.copytree(configured, target, dirs_exist_ok=True)
        target.mkdir(parents=True, exist_ok=True)
    except OSError:
        return configured          # nowhere writable: numba will say so, naming the function
    environ["NUMBA_CACHE_DIR"] = str(target)
    return str(target)
