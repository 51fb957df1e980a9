"""The autopilot link's one-way latency from TIMESYNC round trips (pure)."""

from __future__ import annotations

import math

import pytest

from vehicle.link_latency import LinkLatency

pytestmark = pytest.mark.untimed

MS = 1_000_000  # ns


def test_half_the_median_round_trip_of_matched_answers() -> None:
    latency = LinkLatency(window=5)
    now = 10_000 * MS
    assert math.isnan(latency.one_way_s(now))
    for rtt_ms in (100, 102, 98, 400, 101):  # one answer waited in a queue
        ts1 = latency.request(now)
        now += rtt_ms * MS
        assert latency.reply(ts1, now)
    assert latency.round_trip_s(now) == pytest.approx(0.101)
    assert latency.one_way_s(now) == pytest.approx(0.0505)
    assert (latency.sent, latency.answered, latency.ignored) == (5, 5, 0)


def test_unknown_duplicate_and_lost_answers() -> None:
    latency = LinkLatency(max_pending=3)
    now = 5_000 * MS
    assert not latency.reply(now - 1, now)  # nobody asked: another client's, or forged
    first = latency.request(now)
    assert latency.reply(first, now + 40 * MS)
    assert not latency.reply(first, now + 60 * MS)  # a duplicated answer counts once
    lost = [latency.request(now + i) for i in range(4)]  # the oldest falls out of the window
    assert not latency.reply(lost[0], now + 80 * MS)
    assert latency.reply(lost[3], now + 80 * MS)
    assert latency.ignored == 3


def test_stale_without_recent_answers_and_refuses_impossible_round_trips() -> None:
    latency = LinkLatency(stale_after_s=2.0, max_round_trip_s=2.0)
    now = 1_000 * MS
    ts1 = latency.request(now)
    latency.reply(ts1, now + 50 * MS)
    assert latency.one_way_s(now + 1_000 * MS) == pytest.approx(0.025)
    assert math.isnan(latency.one_way_s(now + 3_000 * MS))  # the link went quiet
    late = latency.request(now)
    assert not latency.reply(late, now + 2_500 * MS)
    with pytest.raises(ValueError, match="window"):
        LinkLatency(window=0)
