"""Suite-wide test configuration.

Tests that start real PX4 SITL (``tests/integration/test_px4_*.py``) use PX4's FIXED ports
(UDP 14540+i, TCP 4560+i), so no two of them may run at once. Each is put in the xdist group
``px4`` here (or may mark itself ``@pytest.mark.xdist_group("px4")``): with pytest-xdist's
``--dist loadgroup`` a group runs in one worker, one test after another. Every other test
picks free ports (``tests.helpers``) and may run beside any test.

Tests marked ``alone`` hold a real-time flight to a tolerance that another worker's load on
this 2-core machine can break (a vehicle process descheduled for tens of milliseconds holds
its last setpoint, and the load swings): under xdist they go in the group ``alone`` and each
runs while the other workers wait between their tests (a lock shared by the workers:
``_SuiteLock``). They are handed out first, so that block is the run's first minutes and no
other worker holds a fixture's processes through it. Without xdist nothing runs beside them.
"""

from __future__ import annotations

import fcntl
import os
import signal
import tempfile
from collections.abc import Generator
from pathlib import Path
from typing import IO

import pytest

from tests.helpers import reserve_launcher_ports

PX4_GROUP = "px4"
ALONE_GROUP = "alone"


def pytest_configure(config: pytest.Config) -> None:
    reserve_launcher_ports()  # in each xdist worker (and in a run without xdist)
    # A shell without job control starts a background pytest with SIGINT ignored, and every
    # child it starts inherits that: a child that relies on Python's default SIGINT handling
    # then ignores the tests' SIGINT and is only SIGKILLed 15 s later. A handled signal is
    # reset to the default at exec, so the children get Python's usual KeyboardInterrupt.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("alone") is not None:
            # One group: the alone tests run back to back, so the others wait only once. An
            # alone test that starts PX4 needs no px4 group: nothing runs beside it.
            item.add_marker(pytest.mark.xdist_group(ALONE_GROUP))
        elif item.path.name.startswith("test_px4_"):
            item.add_marker(pytest.mark.xdist_group(PX4_GROUP))

    # xdist hands out work in this order. The alone block first, while no other worker holds
    # a fixture's processes (a module's sim_link, its vehicles) that would share the cores
    # with it; then the px4 group, the longest chain of tests that must run one after
    # another; then the other multi-process flights (10-40 s each), and last the short tests,
    # which fill the workers' ends evenly. Each keeps its order within.
    def rank(item: pytest.Item) -> int:
        if item.get_closest_marker("alone") is not None:
            return 0
        if item.path.name.startswith("test_px4_"):
            return 1
        return 2 if item.get_closest_marker("integration") is not None else 3

    items.sort(key=rank)


class _SuiteLock:
    """A readers-writer lock across the xdist workers of one run (flock on two files): every
    test holds it shared, an ``alone`` test exclusively. The gate, held by a waiting writer,
    keeps new readers out, so the writer waits only for the tests already running."""

    def __init__(self, controller_pid: int) -> None:
        gate, main = _lock_paths(controller_pid)
        self._gate: IO[bytes] = open(gate, "ab")  # noqa: SIM115 (held for the run)
        self._main: IO[bytes] = open(main, "ab")  # noqa: SIM115
        self.exclusive = False

    def acquire(self, exclusive: bool) -> None:
        if exclusive and self.exclusive:
            return  # kept from the alone test before
        if not exclusive and self.exclusive:
            self.release()
        fcntl.flock(self._gate, fcntl.LOCK_EX)
        if exclusive:
            fcntl.flock(self._main, fcntl.LOCK_EX)
            self.exclusive = True
        else:
            fcntl.flock(self._main, fcntl.LOCK_SH)
            fcntl.flock(self._gate, fcntl.LOCK_UN)

    def release(self) -> None:
        fcntl.flock(self._main, fcntl.LOCK_UN)
        if self.exclusive:
            fcntl.flock(self._gate, fcntl.LOCK_UN)
            self.exclusive = False


def _lock_paths(controller_pid: int) -> tuple[Path, Path]:
    base = Path(tempfile.gettempdir()) / f"loadlift-pytest-{controller_pid}"
    return base.with_suffix(".gate"), base.with_suffix(".main")


# An xdist worker is a child of the run's controller: the controller's pid names the run.
_worker = "PYTEST_XDIST_WORKER" in os.environ
_lock = _SuiteLock(os.getppid()) if _worker else None


def pytest_unconfigure(config: pytest.Config) -> None:
    if not _worker:  # the controller (or a run without xdist) removes the run's lock files
        for path in _lock_paths(os.getpid()):
            path.unlink(missing_ok=True)


def _alone(item: pytest.Item | None) -> bool:
    return item is not None and item.get_closest_marker("alone") is not None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(
    item: pytest.Item, nextitem: pytest.Item | None
) -> Generator[None, None, None]:
    if _lock is None:  # not under xdist
        yield
        return
    _lock.acquire(exclusive=_alone(item))
    try:
        yield
    finally:
        if not (_alone(item) and _alone(nextitem)):  # back-to-back alone tests keep it
            _lock.release()
