"""Suite-wide test configuration.

Tests that start real PX4 SITL (``tests/integration/test_px4_*.py``) use PX4's FIXED ports
(UDP 14540+i, TCP 4560+i), so no two of them may run at once. Each is put in the xdist group
``px4`` here (or may mark itself ``@pytest.mark.xdist_group("px4")``): with pytest-xdist's
``--dist loadgroup`` a group runs in one worker, one test after another. Every other test
picks free ports (``tests.helpers``) and may run beside any test.
"""

from __future__ import annotations

import signal

import pytest

from tests.helpers import reserve_launcher_ports

PX4_GROUP = "px4"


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
        if item.path.name.startswith("test_px4_"):
            item.add_marker(pytest.mark.xdist_group(PX4_GROUP))
