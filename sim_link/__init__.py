"""sim_link: a quadrotor + load plant with a PX4-like flight controller behind MAVLink."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _use_source_keyed_numba_cache() -> None:
    """Point numba's on-disk cache at a folder named after the compiled sources' hash.

    numba checks only the timestamp of the file that defines a cached function, not of the
    files it calls into, so an edit to the dynamics could otherwise leave a stale controller
    loop in the cache. Keying the folder on every kernel source rules that out.
    """
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    package = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    # The folders of sim_link.numba_cache.KERNEL_FOLDERS (not imported: it imports numba).
    for source in sorted([*package.glob("physics/*.py"), *package.glob("autopilot/*.py")]):
        digest.update(source.name.encode())
        digest.update(source.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    folder = base / "loadlift" / f"numba-{digest.hexdigest()[:16]}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only home: numba falls back to its default locations
    # sim_link's own locator first (sim_link/numba_cache.py: one cache for every checkout),
    # then numba's usual ones for anything else. numba imports it when it first caches.
    locators = ",".join(
        [
            "sim_link.numba_cache.PackageCacheLocator",
            "UserProvidedCacheLocator",
            "InTreeCacheLocator",
            "UserWideCacheLocator",
            "IPythonCacheLocator",
            "ZipCacheLocator",
        ]
    )
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    os.environ["NUMBA_CACHE_LOCATOR_CLASSES"] = locators
    try:
        import numba.core.config as numba_config
    except ImportError:
        return
    setattr(numba_config, "CACHE_DIR", str(folder))  # noqa: B010 (untyped module attribute)
    setattr(numba_config, "CACHE_LOCATOR_CLASSES", locators)  # noqa: B010


_use_source_keyed_numba_cache()
