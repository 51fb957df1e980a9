"""Total power of the load-angle signals, as Palunko's table 5.1 (section 5.2.2).

The power spectral density of each load angle comes from Welch's method
(``scipy.signal.welch``, mean removed per segment); its integral over frequency is the signal's
total power ``P_tot``. Angles are converted to degrees first, as in Palunko's table (so
``P_tot`` is in deg^2; Palunko labels it [W]).

Input format (a load-angle log), either

- CSV: a header line ``t,phi,theta`` then one row per sample: time [s], phi_L [rad],
  theta_L [rad], in the plant's convention (docs/conventions.md); other columns are ignored, or
- NPZ: ``numpy.savez(path, t=..., phi=..., theta=...)`` with the same units, or
- a Rerun recording (``.rrd``, ``loadlift sitl --record``): one vehicle's load-angle series
  (``/plots/vehicleN/load_angle``), with time counted from that vehicle's first sample, and
  only while it flies (at least ``AIRBORNE_M`` above the lowest point it was seen at): on the ground
  the load lies beside the vehicle and its angle is not a swing. The telemetry arrives about
  every 20 ms with jitter, so it is interpolated onto an even grid at its median step.

Samples must be evenly spaced (the rate is taken from the median step). ``write_log`` writes the
CSV form. Cut the part of the flight to analyze with ``start_s`` / ``end_s`` (Palunko keeps the
swing-free part).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import welch

SIGNALS = ("phi", "theta")
AIRBORNE_M = 0.3  # a recording's samples count from this height above its lowest one


@dataclass(frozen=True)
class LoadAngleLog:
    t_s: np.ndarray
    phi_rad: np.ndarray
    theta_rad: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, float)
        if t.ndim != 1 or len(t) < 8:
            raise ValueError(f"a load-angle log needs at least 8 samples, got {t.shape}")
        for name in ("phi_rad", "theta_rad"):
            if np.shape(getattr(self, name)) != t.shape:
                raise ValueError(f"{name} must have one value per time sample")
        for name in ("t_s", "phi_rad", "theta_rad"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be finite")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("t must increase strictly")

    def between(self, start_s: float | None, end_s: float | None) -> LoadAngleLog:
        keep = np.ones(len(self.t_s), bool)
        if start_s is not None:
            keep &= self.t_s >= start_s
        if end_s is not None:
            keep &= self.t_s <= end_s
        if np.count_nonzero(keep) < 8:
            raise ValueError(
                f"the window {start_s if start_s is not None else '-'} to "
                f"{end_s if end_s is not None else '-'} s holds {np.count_nonzero(keep)} samples"
                f" (8 needed); the log spans {self.t_s[0]:.2f} to {self.t_s[-1]:.2f} s"
            )
        return LoadAngleLog(self.t_s[keep], self.phi_rad[keep], self.theta_rad[keep])


def read_log(path: Path, vehicle_id: int = 1) -> LoadAngleLog:
    """Read a CSV, NPZ or ``.rrd`` load-angle log (see the module docstring; ``vehicle_id``
    picks the vehicle of a recording); ``ValueError`` if bad."""
    if path.suffix.lower() == ".rrd":
        return read_recorded_load_angles(path, vehicle_id)
    if path.suffix.lower() == ".npz":
        with np.load(path) as data:
            missing = [k for k in ("t", "phi", "theta") if k not in data]
            if missing:
                raise ValueError(f"{path}: missing arrays {missing} (need t, phi, theta)")
            return LoadAngleLog(data["t"], data["phi"], data["theta"])
    with path.open(newline="") as file:
        reader = csv.DictReader(file)
        header = [h.strip() for h in reader.fieldnames or []]
        missing = [k for k in ("t", "phi", "theta") if k not in header]
        if missing:
            raise ValueError(f"{path}: header lacks {missing} (need t,phi,theta)")
        rows = []
        for line, row in enumerate(reader, start=2):
            clean = {k.strip(): v for k, v in row.items() if k is not None}
            try:
                rows.append([float(clean["t"]), float(clean["phi"]), float(clean["theta"])])
            except (TypeError, ValueError):
                raise ValueError(f"{path}:{line}: t, phi, theta must be numbers") from None
    data = np.array(rows, float).reshape(-1, 3)
    return LoadAngleLog(data[:, 0], data[:, 1], data[:, 2])


def read_recorded_load_angles(path: Path, vehicle_id: int = 1) -> LoadAngleLog:
    """One vehicle's load angles from a Rerun recording, on an even time grid."""
    from groundstation.viz.rerun_sink import read_recording

    if not path.is_file():
        raise ValueError(f"no such recording: {path}")
    try:
        recording = read_recording(path)
    except (OSError, RuntimeError) as failure:
        raise ValueError(f"not a readable Rerun recording ({failure})") from None
    series = {}
    for signal in SIGNALS:
        entity = f"/plots/vehicle{vehicle_id}/load_angle/{signal}_deg"
        found = recording.components.get((entity, "Scalars:scalars"))
        if found is None or found.times_ns is None or not found.rows:
            recorded = sorted(
                {p.split("/")[2] for p in recording.entity_paths() if p.startswith("/plots/")}
            )
            raise ValueError(
                f"the recording has no load angles for vehicle {vehicle_id}"
                f" (it has: {', '.join(recorded) or 'none'}); choose one with --vehicle"
            )
        values = np.array([row[0] if row else math.nan for row in found.rows], float)
        series[signal] = (found.times_ns, np.radians(values))
    # phi and theta are logged together; keep the samples both have, once each.
    t_ns, phi = series["phi"]
    theta_t_ns, theta = series["theta"]
    if not np.array_equal(t_ns, theta_t_ns):
        raise ValueError("the recording's phi and theta samples do not share their times")
    down = recording.components.get(
        (f"/plots/vehicle{vehicle_id}/position/down_m", "Scalars:scalars")
    )
    if down is None or down.times_ns is None or not np.array_equal(down.times_ns, t_ns):
        raise ValueError(f"vehicle {vehicle_id}: the recording has no altitude beside the angles")
    height = -np.array([row[0] if row else math.nan for row in down.rows], float)
    t_ns, first = np.unique(t_ns, return_index=True)
    t = (t_ns - t_ns[0]) * 1e-9
    phi, theta, height = phi[first], theta[first], height[first]
    finite = np.isfinite(phi) & np.isfinite(theta)
    ground = np.nanmin(height)
    # A recording without a take-off or landing in it is all flight (or all ground).
    flying = finite & ((height >= ground + AIRBORNE_M) | (np.nanmax(height) < ground + AIRBORNE_M))
    if np.count_nonzero(flying) < 8:
        raise ValueError(
            f"vehicle {vehicle_id}: only {np.count_nonzero(flying)} load-angle samples while "
            f"flying (at least {AIRBORNE_M} m up)"
        )
    airborne = slice(int(np.flatnonzero(flying)[0]), int(np.flatnonzero(flying)[-1]) + 1)
    keep = flying[airborne]
    t, phi, theta = t[airborne][keep], phi[airborne][keep], theta[airborne][keep]
    step = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1] + 1e-9, step)
    return LoadAngleLog(grid, np.interp(grid, t, phi), np.interp(grid, t, theta))


def write_log(path: Path, t_s: np.ndarray, phi_rad: np.ndarray, theta_rad: np.ndarray) -> None:
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["t", "phi", "theta"])
        for row in zip(t_s, phi_rad, theta_rad, strict=True):
            writer.writerow([f"{v:.9g}" for v in row])


@dataclass(frozen=True)
class SignalPower:
    signal: str
    total_power_deg2: float
    peak_frequency_hz: float


def load_angle_power(log: LoadAngleLog, segment_s: float = 10.0) -> list[SignalPower]:
    """Welch PSD of phi_L and theta_L in degrees and its integral, per signal."""
    rate_hz = 1.0 / float(np.median(np.diff(log.t_s)))
    per_segment = max(8, min(len(log.t_s), round(segment_s * rate_hz)))
    result = []
    for name, values in zip(SIGNALS, (log.phi_rad, log.theta_rad), strict=True):
        frequency, density = welch(np.degrees(values), fs=rate_hz, nperseg=per_segment)
        total = float(np.trapezoid(density, frequency))
        peak = float(frequency[int(np.argmax(density))]) if total > 0.0 else math.nan
        result.append(SignalPower(name, total, peak))
    return result
