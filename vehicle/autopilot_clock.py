"""The autopilot's clock as seen from the vehicle process, and trajectory time on it (pure: no
sockets, and no clock is read here; every time comes in as an argument).

PX4 stamps everything with its own clock, time since boot (``time_boot_ms``, TIMESYNC ``tc1``).
On hardware that clock runs at wall speed. In SITL/HIL lockstep it is the simulator's: slower
than wall time on a loaded machine (PX4 SIH here: 0.68x-0.98x), or set by
``PX4_SIM_SPEED_FACTOR`` / sim_link's ``--speed``. A trajectory is a function of the plant's
time, so the vehicle advances it on this clock, not on its own.

``AutopilotClock`` maps the vehicle's monotonic clock to the autopilot's from TIMESYNC round
trips: the vehicle sends ``ts1`` = its monotonic time at local ``l0``, the autopilot answers with
its clock in ``tc1``, read at some instant of the round trip, arriving at ``l1``. So the
autopilot read ``tc1`` at local ``(l0 + l1) / 2``, give or take ``(l1 - l0) / 2``.

The estimate is a weighted least-squares line ``autopilot = a + rate * local`` through the
samples of the last ``window_s``, each weighted by ``1 / (uncertainty + jitter_floor_s)^2``: an
answer that waited in a queue has a long round trip and barely counts, lost answers only thin
the window. Until the samples span ``min_span_s`` only the offset is fitted, at the previous
rate (1.0 at first). Only differences of the mapping matter to a trajectory, so a constant
error (an asymmetric link) cancels; what counts is the rate and that the mapping is continuous.

A sample the line cannot explain starts a new *epoch*: at once when no rate in
``[min_rate, max_rate]`` could have got the autopilot's clock there since the last sample (it
went backwards: PX4 rebooted; or jumped ahead), or after ``outliers_to_reset`` samples in a row
off the line by more than ``outlier_s`` (plus their uncertainty and 5 % of the gap since the
last accepted one: a clock that changed speed during a silence); samples are not judged against
the line until its rate is measured. Users of the mapping must
re-anchor when the epoch changes (``TrajectoryClock`` does).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockMapping:
    """Local monotonic time -> autopilot time, s: ``autopilot_s(local_s)``. Immutable, so the
    thread that estimates can replace it while another reads it without a lock."""

    epoch: int
    """0: no sample yet (the mapping is the local clock itself); +1 at every reset."""
    local_ref_s: float
    autopilot_ref_s: float
    rate: float
    """Autopilot seconds per local second."""
    rate_measured: bool
    """True when ``rate`` comes from samples spanning ``min_span_s`` (else it is the prior)."""

    def autopilot_s(self, local_s: float) -> float:
        return self.autopilot_ref_s + self.rate * (local_s - self.local_ref_s)


WALL_MAPPING = ClockMapping(0, 0.0, 0.0, 1.0, False)


@dataclass(frozen=True)
class _Sample:
    local_s: float
    autopilot_s: float
    uncertainty_s: float


class AutopilotClock:
    """The running estimate; ``observe`` each sample, read ``mapping``."""

    def __init__(
        self,
        *,
        window_s: float = 5.0,
        min_span_s: float = 1.0,
        max_samples: int = 200,
        jitter_floor_s: float = 0.0005,
        outlier_s: float = 0.02,
        outliers_to_reset: int = 3,
        reset_tolerance_s: float = 0.5,
        min_rate: float = 0.01,
        max_rate: float = 100.0,
    ) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window_s must be > 0, got {window_s}")
        if not (math.isfinite(min_span_s) and 0.0 < min_span_s <= window_s):
            raise ValueError(f"min_span_s must be in (0, window_s], got {min_span_s}")
        if max_samples < 2:
            raise ValueError(f"max_samples must be >= 2, got {max_samples}")
        if outliers_to_reset < 1:
            raise ValueError(f"outliers_to_reset must be >= 1, got {outliers_to_reset}")
        if not 0.0 < min_rate < 1.0 < max_rate:
            raise ValueError(f"need 0 < min_rate < 1 < max_rate, got {min_rate}, {max_rate}")
        self.window_s = window_s
        self.min_span_s = min_span_s
        self.jitter_floor_s = jitter_floor_s
        self.outlier_s = outlier_s
        self.outliers_to_reset = outliers_to_reset
        self.reset_tolerance_s = reset_tolerance_s
        self.min_rate = min_rate
        self.max_rate = max_rate
        self._samples: deque[_Sample] = deque(maxlen=max_samples)
        self._outliers: list[_Sample] = []
        self._last: _Sample | None = None  # the last accepted sample
        self.mapping = WALL_MAPPING
        self.accepted = 0
        self.rejected = 0  # outliers and malformed samples
        self.resets = 0  # epochs after the first

    def observe(self, autopilot_s: float, local_s: float, uncertainty_s: float = 0.0) -> bool:
        """The autopilot's clock read ``autopilot_s`` at local time ``local_s`` (both s), give
        or take ``uncertainty_s``. Returns whether the sample was used."""
        if not (
            math.isfinite(autopilot_s)
            and math.isfinite(local_s)
            and math.isfinite(uncertainty_s)
            and uncertainty_s >= 0.0
        ):
            self.rejected += 1
            return False
        sample = _Sample(local_s, autopilot_s, uncertainty_s)
        last = self._last
        if last is None:
            self._new_epoch([sample])
            return True
        gap = max(0.0, local_s - last.local_s)
        tolerance = self.reset_tolerance_s + uncertainty_s + last.uncertainty_s
        advanced = autopilot_s - last.autopilot_s
        if not self.min_rate * gap - tolerance <= advanced <= self.max_rate * gap + tolerance:
            self._new_epoch([sample])  # no plausible rate gets there: rebooted, or jumped
            return True
        residual = autopilot_s - self.mapping.autopilot_s(local_s)
        allowed = self.outlier_s + 2.0 * uncertainty_s + 0.05 * self.mapping.rate * gap
        if self.mapping.rate_measured and abs(residual) > allowed:
            self._outliers.append(sample)
            if len(self._outliers) >= self.outliers_to_reset:
                self._new_epoch(self._outliers)
                return True
            self.rejected += 1
            return False
        self._outliers.clear()
        self._accept(sample)
        return True

    def _new_epoch(self, samples: list[_Sample]) -> None:
        if self.mapping.epoch > 0:
            self.resets += 1
        self._samples.clear()
        self._outliers = []
        epoch = self.mapping.epoch + 1
        # The prior rate carries over: the same simulator on the same machine, most likely.
        self.mapping = ClockMapping(epoch, 0.0, 0.0, self.mapping.rate, False)
        for sample in samples:
            self._accept(sample)

    def _accept(self, sample: _Sample) -> None:
        self.accepted += 1
        self._last = sample
        self._samples.append(sample)
        while self._samples and self._samples[0].local_s < sample.local_s - self.window_s:
            self._samples.popleft()
        self._fit()

    def _fit(self) -> None:
        samples = self._samples
        weights = [1.0 / (s.uncertainty_s + self.jitter_floor_s) ** 2 for s in samples]
        total = sum(weights)
        x_mean = sum(w * s.local_s for w, s in zip(weights, samples, strict=True)) / total
        y_mean = sum(w * s.autopilot_s for w, s in zip(weights, samples, strict=True)) / total
        span = max(s.local_s for s in samples) - min(s.local_s for s in samples)
        rate = self.mapping.rate
        measured = False
        if span >= self.min_span_s:
            sxx = sum(w * (s.local_s - x_mean) ** 2 for w, s in zip(weights, samples, strict=True))
            sxy = sum(
                w * (s.local_s - x_mean) * (s.autopilot_s - y_mean)
                for w, s in zip(weights, samples, strict=True)
            )
            if sxx > 0.0:
                rate = min(max(sxy / sxx, self.min_rate), self.max_rate)
                measured = True
        self.mapping = ClockMapping(self.mapping.epoch, x_mean, y_mean, rate, measured)


class TrajectoryClock:
    """Time into one trajectory, s. Before its start (a local monotonic time: the ground
    station's shared Unix start time, converted on this machine) it runs on the local clock and
    is negative; from the start on it is the autopilot time elapsed since that instant.

    It never runs backwards (a refit that moves the mapping back by a millisecond holds the
    trajectory for that long), and a new epoch of the mapping continues it from where it was.
    """

    def __init__(self, start_local_s: float) -> None:
        self.start_local_s = start_local_s
        self._epoch = -1  # not started yet
        self._autopilot_start_s = math.nan
        self._last_local_s = -math.inf
        self._last_t_s = -math.inf

    @property
    def started(self) -> bool:
        return self._epoch >= 0

    def t_s(self, mapping: ClockMapping, local_s: float) -> float:
        if not self.started:
            if local_s < self.start_local_s:
                return local_s - self.start_local_s
            self._epoch = mapping.epoch
            self._autopilot_start_s = mapping.autopilot_s(self.start_local_s)
            self._last_local_s = self.start_local_s
            self._last_t_s = 0.0
        elif mapping.epoch != self._epoch:
            # The autopilot's clock was reset: go on from the last value at the new rate.
            self._epoch = mapping.epoch
            self._autopilot_start_s = mapping.autopilot_s(self._last_local_s) - self._last_t_s
        t = max(mapping.autopilot_s(local_s) - self._autopilot_start_s, self._last_t_s)
        if local_s >= self._last_local_s:
            self._last_local_s = local_s
            self._last_t_s = t
        return t
