"""numba's cache locator for sim_link's kernels: every checkout of the same sources shares one
compiled cache.

numba files a function's cache under a folder named after the absolute path of its source
folder, so each clone or worktree compiled the kernels anew (about a minute of CPU, in every
process that started before the first one finished). The folder sim_link points numba at is
already named after the kernels' sources (``sim_link/__init__.py``), and numba checks each
entry against its source file's hash, so within it the package-relative folder is enough.
"""

from __future__ import annotations

import os
from typing import Any

from numba.core import config
from numba.core.caching import UserProvidedCacheLocator

_PACKAGE = os.path.dirname(os.path.abspath(__file__))
KERNEL_FOLDERS = ("physics", "autopilot")  # the sources sim_link/__init__.py hashes


def _cache_dir() -> str:
    return str(getattr(config, "CACHE_DIR", "") or "")  # set at run time (sim_link/__init__.py)


class PackageCacheLocator(UserProvidedCacheLocator):
    def __init__(self, py_func: Any, py_file: str) -> None:
        super().__init__(py_func, py_file)
        folder = os.path.relpath(os.path.dirname(os.path.abspath(py_file)), _PACKAGE)
        self._cache_path = os.path.join(_cache_dir(), folder)

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> PackageCacheLocator | None:
        folder = os.path.relpath(os.path.dirname(os.path.abspath(py_file)), _PACKAGE)
        if folder not in KERNEL_FOLDERS or not _cache_dir():
            return None  # not a sim_link kernel: numba's own locators decide
        locator: PackageCacheLocator | None = super().from_function(py_func, py_file)
        return locator
