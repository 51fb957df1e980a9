"""20 % MAVLink loss plus 50 ms latency on the offboard link: the default mission still
completes, with residual swing at most twice the clean run's. Two full missions (about a
minute): marked slow, outside the default suite; run with ``pytest -m slow``."""

from __future__ import annotations

import pytest

from groundstation.fault_bench import bench_link_faults

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.mark.timeout(900)
def test_default_mission_completes_under_loss_and_latency_with_bounded_swing() -> None:
    result = bench_link_faults(20.0, 50.0)
    assert result["clean_ok"] and result["faulty_ok"], result
    lost = result["mavlink_lost"]["1"]
    # The fault really acted: about a fifth of the datagrams lost, every one delayed.
    assert 0.15 < lost["dropped"] / lost["datagrams"] < 0.25
    assert lost["delayed"] == lost["datagrams"] - lost["dropped"]
    assert result["residual_swing_ratio"] <= 2.0, result
