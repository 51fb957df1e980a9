"""The autopilot's clock from TIMESYNC round trips, and trajectory time on it (pure)."""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable

import pytest

from vehicle.autopilot_clock import WALL_MAPPING, AutopilotClock, ClockMapping, TrajectoryClock

pytestmark = pytest.mark.untimed

PERIOD_S = 0.2  # the vehicle's TIMESYNC probe period


def linear(rate: float, boot_local_s: float = 100.0) -> Callable[[float], float]:
    """An autopilot that booted at local ``boot_local_s`` and runs at ``rate``."""
    return lambda local_s: rate * (local_s - boot_local_s)


def probe(
    clock: AutopilotClock,
    autopilot: Callable[[float], float],
    sent_local_s: float,
    out_s: float = 0.0002,
    back_s: float = 0.0002,
) -> bool:
    """One TIMESYNC round trip as the vehicle sees it: sent at ``sent_local_s``, read by the
    autopilot ``out_s`` later, answered ``back_s`` after that."""
    tc1 = autopilot(sent_local_s + out_s)
    arrived = sent_local_s + out_s + back_s
    return clock.observe(tc1, 0.5 * (sent_local_s + arrived), 0.5 * (arrived - sent_local_s))


def run(
    clock: AutopilotClock,
    autopilot: Callable[[float], float],
    start_s: float,
    end_s: float,
    delays: Callable[[], tuple[float, float]] = lambda: (0.0002, 0.0002),
    lost: Callable[[], bool] = lambda: False,
) -> float:
    t = start_s
    while t < end_s:
        if not lost():
            probe(clock, autopilot, t, *delays())
        t += PERIOD_S
    return t


@pytest.mark.parametrize("rate", [0.5, 1.0, 2.0])
def test_rate_and_mapping_of_a_steady_clock(rate: float) -> None:
    clock = AutopilotClock()
    autopilot = linear(rate)
    assert clock.mapping is WALL_MAPPING and clock.mapping.autopilot_s(3.0) == 3.0
    run(clock, autopilot, 110.0, 110.5)
    assert not clock.mapping.rate_measured  # less than min_span_s of samples: the prior rate
    now = run(clock, autopilot, 110.6, 114.0)
    mapping = clock.mapping
    assert mapping.rate_measured and mapping.epoch == 1
    assert mapping.rate == pytest.approx(rate, rel=1e-4)
    for local_s in (now - 2.0, now, now + 0.5):  # interpolated and extrapolated
        assert mapping.autopilot_s(local_s) == pytest.approx(autopilot(local_s), abs=1e-4)
    assert (clock.resets, clock.rejected) == (0, 0)


def test_queueing_jitter_on_either_leg_barely_moves_the_estimate() -> None:
    """A third of the answers wait up to 80 ms in a queue on one leg (a busy machine): their
    midpoint is off by up to 40 ms, but so is their uncertainty, and they weigh little."""
    rng = random.Random(7)

    def delays() -> tuple[float, float]:
        out, back = rng.uniform(0.0001, 0.001), rng.uniform(0.0001, 0.001)
        if rng.random() < 0.33:
            if rng.random() < 0.5:
                out += rng.uniform(0.0, 0.08)
            else:
                back += rng.uniform(0.0, 0.08)
        return out, back

    autopilot = linear(0.5)
    clock = AutopilotClock()
    now = run(clock, autopilot, 110.0, 130.0, delays)
    assert clock.mapping.rate == pytest.approx(0.5, rel=2e-3)
    assert clock.mapping.autopilot_s(now) == pytest.approx(autopilot(now), abs=0.002)
    assert clock.resets == 0


def test_lost_answers_and_a_long_silence() -> None:
    rng = random.Random(3)
    autopilot = linear(0.5)
    clock = AutopilotClock()
    now = run(clock, autopilot, 110.0, 120.0, lost=lambda: rng.random() < 0.5)
    assert clock.mapping.rate == pytest.approx(0.5, rel=1e-3)
    # 20 s without an answer (longer than the window): extrapolated on the last rate, and the
    # first answer after it fits; no reset.
    silent_until = now + 20.0
    assert clock.mapping.autopilot_s(silent_until) == pytest.approx(
        autopilot(silent_until), abs=0.002
    )
    assert probe(clock, autopilot, silent_until)
    run(clock, autopilot, silent_until + PERIOD_S, silent_until + 3.0)
    assert clock.mapping.rate == pytest.approx(0.5, rel=1e-3) and clock.resets == 0
    assert clock.mapping.epoch == 1


def test_a_clock_that_changed_speed_during_a_silence_is_followed_within_seconds() -> None:
    slow = linear(0.5)
    clock = AutopilotClock()
    now = run(clock, slow, 110.0, 115.0)
    # Silent for 4 s, in which the simulator went from 0.5x to 0.8x.
    change_s = now + 1.0

    def changed(local_s: float) -> float:
        return slow(change_s) + 0.8 * (local_s - change_s) if local_s > change_s else slow(local_s)

    back = now + 4.0
    run(clock, changed, back, back + 4.0)
    assert clock.mapping.rate == pytest.approx(0.8, rel=1e-3)
    assert clock.mapping.autopilot_s(back + 4.0) == pytest.approx(changed(back + 4.0), abs=1e-3)


def test_a_single_outlier_is_dropped() -> None:
    autopilot = linear(1.0)
    clock = AutopilotClock()
    now = run(clock, autopilot, 110.0, 114.0)
    before = clock.mapping
    assert not clock.observe(autopilot(now) + 0.2, now, 0.0001)  # a forged or garbled answer
    assert clock.mapping == before and clock.rejected == 1
    assert probe(clock, autopilot, now + PERIOD_S)
    assert not clock.observe(math.nan, now, 0.0) and not clock.observe(1.0, now, -1.0)


@pytest.mark.parametrize("jump_s", [-50.0, +80.0, +0.3])
def test_a_reset_or_jump_of_the_autopilot_clock_starts_a_new_epoch(jump_s: float) -> None:
    """PX4 rebooted (its clock restarts, here 50 s back) or its clock jumped: a new epoch;
    a small jump (0.3 s) takes three answers in a row off the line."""
    autopilot = linear(0.5)
    clock = AutopilotClock()
    now = run(clock, autopilot, 110.0, 116.0)

    def jumped(local_s: float) -> float:
        return autopilot(local_s) + jump_s

    run(clock, jumped, now, now + 3.0)
    assert clock.mapping.epoch == 2 and clock.resets == 1
    assert clock.mapping.rate == pytest.approx(0.5, rel=1e-3)  # the prior rate carried over
    assert clock.mapping.autopilot_s(now + 3.0) == pytest.approx(jumped(now + 3.0), abs=1e-3)


def test_trajectory_time_waits_on_the_wall_clock_then_runs_on_the_autopilots() -> None:
    mapping = ClockMapping(1, 200.0, 50.0, 0.5, True)
    clock = TrajectoryClock(start_local_s=210.0)
    assert clock.t_s(mapping, 208.5) == pytest.approx(-1.5)  # before the start: wall seconds
    assert not clock.started
    assert clock.t_s(mapping, 210.0) == pytest.approx(0.0)
    assert clock.t_s(mapping, 214.0) == pytest.approx(2.0)  # 4 wall s at 0.5x
    # A refit moves the mapping back by 1 ms: the trajectory waits, it never runs backwards.
    refit = ClockMapping(1, 200.0, 49.999, 0.5, True)
    assert clock.t_s(refit, 214.0) == pytest.approx(2.0)
    assert clock.t_s(refit, 214.01) == pytest.approx(2.004)


def test_a_start_already_past_counts_the_autopilot_time_since_it() -> None:
    mapping = ClockMapping(1, 200.0, 50.0, 0.5, True)
    clock = TrajectoryClock(start_local_s=209.0)  # the command arrived 1 s late
    assert clock.t_s(mapping, 210.0) == pytest.approx(0.5)


def test_trajectory_time_is_continuous_across_a_reset_of_the_autopilot_clock() -> None:
    autopilot = linear(0.5)
    clock = AutopilotClock()
    now = run(clock, autopilot, 110.0, 116.0)
    trajectory = TrajectoryClock(start_local_s=now)
    rebooted = linear(0.5, boot_local_s=now + 2.0)
    times = []
    local_s = now
    while local_s < now + 6.0:
        if abs(local_s / PERIOD_S - round(local_s / PERIOD_S)) < 1e-6:
            probe(clock, autopilot if local_s < now + 2.0 else rebooted, local_s)
        times.append(trajectory.t_s(clock.mapping, local_s))
        local_s = round(local_s + 0.01, 6)  # the 100 Hz setpoint loop
    assert clock.resets == 1
    steps = [b - a for a, b in itertools.pairwise(times)]
    assert min(steps) >= 0.0 and max(steps) < 0.006  # 0.005 s per tick at 0.5x, no jump
    assert times[-1] == pytest.approx(0.5 * 6.0, abs=0.02)


def test_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="window_s"):
        AutopilotClock(window_s=0.0)
    with pytest.raises(ValueError, match="min_span_s"):
        AutopilotClock(window_s=1.0, min_span_s=2.0)
    with pytest.raises(ValueError, match="min_rate"):
        AutopilotClock(min_rate=2.0)
