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
    for source in sorted([*package.glob("physics/*.py"), *package.glob("autopilot/*.py")]):
        digest.update(source.name.encode())
        digest.update(source.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    folder = base / "loadlift" / f"numba-{digest.hexdigest()[:16]}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only home: numba falls back to its default locations
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    try:
        import numba.core.config as numba_config
    except ImportError:
        return
    setattr(numba_config, "CACHE_DIR", str(folder))  # noqa: B010 (untyped module attribute)


_use_source_keyed_numba_cache()
