"""Suite-wide test configuration.

Tests that start real PX4 SITL (``tests/integration/test_px4_*.py``) may run side by side:
each run reserves its PX4 instance slots (``px4_sitl.reserve_instances``: their ports follow
from the instance number, UDP 14540+i, TCP 4560+i, and a lock file per slot keeps two runs
starting at once apart). Every other test picks free ports (``tests.helpers``).

Tests marked ``alone`` hold a real-time flight to a tolerance that another worker's load on
this 2-core machine can break (a vehicle process descheduled for tens of milliseconds holds
its last setpoint, and the load swings): under xdist they go in the group ``alone`` and each
runs while the other workers wait between their tests (a lock shared by the workers:
``_SuiteLock``). They are handed out first, so that block is the run's first minutes and no
other worker holds a fixture's processes through it. Without xdist nothing runs beside them.

Tests marked ``untimed`` (whole modules: planners, physics, parsers; nothing they assert
depends on how fast they run) run at the idle CPU priority under xdist (Linux SCHED_IDLE,
every thread of the worker, so the processes they start too): the kernel gives them only the
CPU time the other tests leave unused. They are handed out right after the alone block, and
one at a time they run beside it, on the CPU time the alone tests leave idle; those that
start processes (marked ``integration`` too) wait for the block's end. A worker returns to
normal priority for its next test. Where the priority cannot be restored (no root,
RLIMIT_NICE under 20) untimed tests are ordinary tests.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import tempfile
import threading
from collections.abc import Generator
from pathlib import Path
from typing import IO

import pytest

from tests.helpers import reserve_launcher_ports

ALONE_GROUP = "alone"
UNTIMED = "untimed"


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
            # One group: the alone tests run back to back, so the others wait only once.
            item.add_marker(pytest.mark.xdist_group(ALONE_GROUP))

    # xdist hands out work in this order (--no-loadscope-reorder keeps it). The alone block
    # first, while no other worker holds a fixture's processes (a module's sim_link, its
    # vehicles) that would share the cores with it; the in-process untimed tests beside it;
    # then the real-PX4 flights (the longest, 20-50 s each); then the other multi-process
    # tests (10-40 s), and last the short tests, which fill the workers' ends evenly. Each
    # keeps its order within.
    def rank(item: pytest.Item) -> int:
        integration = item.get_closest_marker("integration") is not None
        if item.get_closest_marker("alone") is not None:
            return 0
        if _untimed(item) and not integration:
            return 1
        if item.path.name.startswith("test_px4_"):
            return 2
        return 3 if integration else 4

    items.sort(key=rank)


class _SuiteLock:
    """A readers-writer lock across the xdist workers of one run (flock on two files): every
    test holds it shared, an ``alone`` test exclusively. The gate, held by a waiting writer,
    keeps new readers out, so the writer waits only for the tests already running."""

    def __init__(self, controller_pid: int) -> None:
        gate, main, overlap = _lock_paths(controller_pid)
        self._gate: IO[bytes] = open(gate, "ab")  # noqa: SIM115 (held for the run)
        self._main: IO[bytes] = open(main, "ab")  # noqa: SIM115
        self._overlap: IO[bytes] = open(overlap, "ab")  # noqa: SIM115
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

    def alone_running(self) -> bool:
        """Whether an alone test holds the lock now (a probe; it may start right after)."""
        try:
            fcntl.flock(self._main, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(self._main, fcntl.LOCK_UN)
        return False

    def acquire_overlap(self) -> None:
        fcntl.flock(self._overlap, fcntl.LOCK_EX)

    def release_overlap(self) -> None:
        fcntl.flock(self._overlap, fcntl.LOCK_UN)

    def release(self) -> None:
        fcntl.flock(self._main, fcntl.LOCK_UN)
        if self.exclusive:
            fcntl.flock(self._gate, fcntl.LOCK_UN)
            self.exclusive = False


def _lock_paths(controller_pid: int) -> tuple[Path, Path, Path]:
    base = Path(tempfile.gettempdir()) / f"loadlift-pytest-{controller_pid}"
    return base.with_suffix(".gate"), base.with_suffix(".main"), base.with_suffix(".overlap")


# An xdist worker is a child of the run's controller: the controller's pid names the run.
_worker = "PYTEST_XDIST_WORKER" in os.environ
_lock = _SuiteLock(os.getppid()) if _worker else None


def pytest_unconfigure(config: pytest.Config) -> None:
    if not _worker:  # the controller (or a run without xdist) removes the run's lock files
        for path in _lock_paths(os.getpid()):
            path.unlink(missing_ok=True)


def _alone(item: pytest.Item | None) -> bool:
    return item is not None and item.get_closest_marker("alone") is not None


def _untimed(item: pytest.Item) -> bool:
    return item.get_closest_marker(UNTIMED) is not None


def _set_policy(policy: int) -> None:
    """Every thread of this process (the policy is per thread; a thread or process inherits
    its creator's): the test's own, Zenoh's and the numba or BLAS pools alike."""
    for task in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
            os.sched_setscheduler(int(task), policy, os.sched_param(0))


def _idle_priority_can_be_restored() -> bool:
    """Leaving SCHED_IDLE needs CAP_SYS_NICE or RLIMIT_NICE >= 20 (sched(7)); tried in a
    thread of its own so that a refusal leaves no other thread idle."""
    if not hasattr(os, "SCHED_IDLE"):
        return False
    restored: list[bool] = []

    def attempt() -> None:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            restored.append(True)
        except PermissionError:
            restored.append(False)

    thread = threading.Thread(target=attempt)
    thread.start()
    thread.join()
    return restored == [True]


_idle_priority = _worker and _idle_priority_can_be_restored()
_idle_now = False


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(
    item: pytest.Item, nextitem: pytest.Item | None
) -> Generator[None, None, None]:
    global _idle_now
    if _lock is None:  # not under xdist
        yield
        return
    if _idle_priority and _untimed(item):
        if not _idle_now:
            _set_policy(os.SCHED_IDLE)
            _idle_now = True
        # Beside an alone test: one untimed test at a time, and none that starts processes.
        # The idle priority is no full shield on this machine's kernel, which does not
        # preempt a task inside a system call (exec, a large mmap): with three untimed
        # workers beside the alone block, the browser and the benchmarks among them, two
        # alone tests once missed their bounds (0.152 > 0.15 deg of residual swing).
        if item.get_closest_marker("integration") is not None:
            _lock.acquire(exclusive=False)
            try:
                yield
            finally:
                _lock.release()
            return
        overlap = _lock.alone_running()
        if overlap:
            _lock.acquire_overlap()
        try:
            yield
        finally:
            if overlap:
                _lock.release_overlap()
        return
    if _idle_now:
        _set_policy(os.SCHED_OTHER)
        _idle_now = False
    _lock.acquire(exclusive=_alone(item))
    try:
        yield
    finally:
        if not (_alone(item) and _alone(nextitem)):  # back-to-back alone tests keep it
            _lock.release()
