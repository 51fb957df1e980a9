"""One-way latency of the autopilot link, from MAVLink TIMESYNC round trips (pure, no sockets).

The vehicle sends TIMESYNC with ``tc1 = 0`` and ``ts1`` = its monotonic clock in ns; PX4 (and
sim_link) answers with its own time in ``tc1`` and ``ts1`` echoed. The round trip needs no
clock sync, and half of it is the one-way latency on a symmetric link. The estimate is the
median of the recent round trips, so one datagram that waited in a queue does not move it;
it goes stale (NaN) when no answer came for ``stale_after_s``, e.g. over a lost link.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from statistics import median

PROBE_PERIOD_S = 0.2
"""How often the vehicle sends a TIMESYNC request (5 Hz: a few bytes, against 50 Hz setpoints)."""


class LinkLatency:
    """Round trips of TIMESYNC requests, matched by their ``ts1``."""

    def __init__(
        self,
        window: int = 25,
        stale_after_s: float = 2.0,
        max_pending: int = 32,
        max_round_trip_s: float = 2.0,
    ) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._round_trips: deque[tuple[float, float]] = deque(maxlen=window)
        self._pending: OrderedDict[int, None] = OrderedDict()
        self._max_pending = max_pending
        self._stale_after_s = stale_after_s
        self._max_round_trip_s = max_round_trip_s
        self.sent = 0
        self.answered = 0
        self.ignored = 0  # replies to no request of ours (another client's, late or forged)

    def request(self, now_ns: int) -> int:
        """Register a request sent at ``now_ns`` (monotonic ns); returns its ``ts1``."""
        while now_ns in self._pending:  # two requests in one nanosecond stay distinct
            now_ns += 1
        self._pending[now_ns] = None
        while len(self._pending) > self._max_pending:
            self._pending.popitem(last=False)  # lost on the link: never answered
        self.sent += 1
        return now_ns

    def reply(self, ts1: int, now_ns: int) -> bool:
        """An answer with ``ts1`` arrived at ``now_ns``; False if it matches no request."""
        if ts1 not in self._pending:
            self.ignored += 1
            return False
        del self._pending[ts1]
        round_trip_s = (now_ns - ts1) / 1e9
        if not 0.0 <= round_trip_s <= self._max_round_trip_s:
            self.ignored += 1
            return False
        self._round_trips.append((now_ns / 1e9, round_trip_s))
        self.answered += 1
        return True

    def round_trip_s(self, now_ns: int) -> float:
        """Median round trip of the recent answers, s (NaN when none is recent)."""
        if not self._round_trips or now_ns / 1e9 - self._round_trips[-1][0] > self._stale_after_s:
            return math.nan
        return float(median(rtt for _, rtt in self._round_trips))

    def one_way_s(self, now_ns: int) -> float:
        """Half the median round trip, s (NaN when stale)."""
        return 0.5 * self.round_trip_s(now_ns)
