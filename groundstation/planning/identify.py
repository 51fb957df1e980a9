"""Identify the closed-loop tracking model (``swing.TrackingModel``) from a flight.

The closed-loop DP and the navigation planner predict how the vehicle tracks a reference and
how its load swings with ``TrackingModel``; by default its gains are the stand-in's (PX4's
default MPC_*/MC_* values). A real autopilot tracks differently (its estimator, its filters,
its timing), so the model is fitted to a flight of the autopilot actually flown:

- The flight: a uniform-rate record of the reference the vehicle flew (its setpoint
  position), the vehicle's position and the load angles, read from a Rerun recording of
  ``loadlift sitl --record`` (``read_recording_flight``) or from an in-process flight
  (``flight_from_log``). The reference's velocity and acceleration (the feed-forward the vehicle
  sent with it) are its derivatives (Savitzky-Golay, ``DERIVATIVE_WINDOW_S``).
- The fit: ``scipy.optimize.least_squares`` over the model's cascade gains (``FITTED``, in log
  space, so they stay positive) and a reference delay (timing between the setpoint the vehicle
  logs and the one the autopilot acts on, a nuisance that shifts the response but does not
  change the swing), with a constant offset of each measured load angle. The residuals are
  the predicted minus the measured position (per ``POSITION_SIGMA_M``) and load angle as the
  plant measures it, from the thrust axis (per ``ANGLE_SIGMA_RAD``), north and east.
- The model file (JSON, ``save_model`` / ``load_model``): the model's fields, the fit's
  quality and where it came from. ``loadlift tune --identify FLIGHT --output MODEL.json``
  writes it; missions point to it with ``trajectory.tracking_model`` and ``loadlift plan
  swing-free`` takes it with ``--tracking-model``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from groundstation.planning.swing import (
    TRACK_ANGLE,
    TRACK_NX,
    TRACK_POS,
    TRACK_TILT,
    TrackingModel,
)
from vehicle.interface import SampledTrajectory, Trajectory

MODEL_FORMAT = "loadlift-tracking-model"
MODEL_VERSION = 1
SAMPLE_PERIOD_S = 0.02
DERIVATIVE_WINDOW_S = 0.5
POSITION_SIGMA_M = 0.01
ANGLE_SIGMA_RAD = math.radians(0.2)
MAX_DELAY_S = 0.4
FITTED = ("position_p", "velocity_p", "velocity_i", "velocity_d", "attitude_p")
# Plausible ranges of every model field: a model file outside them is refused.
FIELD_RANGES: dict[str, tuple[float, float]] = {
    "vehicle_mass_kg": (0.05, 100.0),
    "load_mass_kg": (0.0, 50.0),
    "cable_length_m": (0.05, 10.0),
    "drag_n_s_m": (0.0, 100.0),
    "position_p": (0.01, 20.0),
    "velocity_p": (0.01, 50.0),
    "velocity_i": (0.0, 50.0),
    "velocity_d": (0.0, 5.0),
    "attitude_p": (0.1, 100.0),
    "rate_p": (0.1, 1000.0),
    "rate_d": (0.0, 10.0),
    "gravity_m_s2": (9.0, 10.5),
}
_BOUNDS = {
    "position_p": (0.05, 10.0),
    "velocity_p": (0.05, 20.0),
    "velocity_i": (0.005, 20.0),
    "velocity_d": (0.005, 3.0),
    "attitude_p": (0.5, 50.0),
    "rate_p": (1.0, 500.0),
    "rate_d": (0.005, 5.0),
}


class IdentificationError(ValueError):
    """A flight or model file that cannot be used: names the file and the field."""


@dataclass(frozen=True)
class IdentificationFlight:
    """A flight on a uniform time grid. ``load_angles_rad`` are (phi_L, theta_L) as the plant
    reports them (from the thrust axis); ``reference_ned_m`` is the setpoint position the
    vehicle flew to."""

    t_s: np.ndarray  # (K,) uniform, SAMPLE_PERIOD_S apart
    reference_ned_m: np.ndarray  # (K, 3)
    position_ned_m: np.ndarray  # (K, 3)
    load_angles_rad: np.ndarray  # (K, 2)
    source: str = ""

    def __post_init__(self) -> None:
        k = len(self.t_s)
        for name, width in (("reference_ned_m", 3), ("position_ned_m", 3), ("load_angles_rad", 2)):
            value = getattr(self, name)
            if value.shape != (k, width):
                raise IdentificationError(f"{self.source}: {name}: must be ({k}, {width})")
            if not np.all(np.isfinite(value)):
                raise IdentificationError(f"{self.source}: {name}: must be finite")
        if k < 100:
            raise IdentificationError(
                f"{self.source}: the flight holds {k} samples ({k * SAMPLE_PERIOD_S:.1f} s); "
                "identification needs at least 2 s of flight with a reference"
            )

    @property
    def dt_s(self) -> float:
        return float(self.t_s[1] - self.t_s[0])

    def reference_derivatives(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 3) velocity and acceleration of the reference."""
        window = max(5, 2 * round(DERIVATIVE_WINDOW_S / self.dt_s / 2) + 1)
        velocity = savgol_filter(self.reference_ned_m, window, 3, deriv=1, delta=self.dt_s, axis=0)
        acceleration = savgol_filter(
            self.reference_ned_m, window, 3, deriv=2, delta=self.dt_s, axis=0
        )
        return velocity, acceleration

    def excitation_m(self) -> float:
        """How far the reference moves horizontally (peak-to-peak, the larger axis)."""
        span = np.ptp(self.reference_ned_m[:, :2], axis=0)
        return float(np.max(span))


def flight_from_log(log: Any, source: str = "in-process flight") -> IdentificationFlight:
    """An in-process ``evaluate.FlightLog`` (sampled every SAMPLE_PERIOD_S from t = 0)."""
    return _resampled(
        np.asarray(log.t_s, float),
        np.asarray(log.reference_position_ned_m, float),
        np.asarray(log.position_ned_m, float),
        np.asarray(log.load_angles_rad, float),
        source,
    )


def read_recording_flight(
    path: Path | str, vehicle_id: int = 1, clock_rate: float = 1.0
) -> IdentificationFlight:
    """The offboard part of a flight in a ``loadlift sitl --record`` recording: from the first
    to the last sample with a setpoint, the load measured and the vehicle in the air.
    ``clock_rate`` is the autopilot's clock rate during the flight (the summary's
    ``autopilot_clock_rate``): the recording's times are wall seconds, the model's plant
    seconds."""
    from groundstation.viz.rerun_sink import plots_path, read_recording

    source = str(path)
    if not Path(path).is_file():
        raise IdentificationError(f"{source}: no such flight recording")
    if not (math.isfinite(clock_rate) and 0.01 <= clock_rate <= 100.0):
        raise IdentificationError(f"--clock-rate must be in [0.01, 100], got {clock_rate}")
    try:
        contents = read_recording(path)
    except Exception as error:  # Rerun's reader raises its own types
        raise IdentificationError(f"{source}: not a readable Rerun recording ({error})") from None
    base = "/" + plots_path(vehicle_id)
    names = {
        "reference": [f"setpoint/{a}_m" for a in ("north", "east", "down")],
        "position": [f"position/{a}_m" for a in ("north", "east", "down")],
        "angles": ["load_angle/phi_deg", "load_angle/theta_deg"],
    }
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for group in names.values():
        for name in group:
            component = contents.components.get((f"{base}/{name}", "Scalars:scalars"))
            if component is None or component.times_ns is None:
                raise IdentificationError(
                    f"{source}: {base}/{name}: missing (a recording of `loadlift sitl --record` "
                    f"with vehicle {vehicle_id}?)"
                )
            values = np.array([row[0] if row else math.nan for row in component.rows], float)
            series[name] = (component.times_ns.astype(float) / 1e9, values)
    # Every series on the position's timestamps (they share the telemetry's sample times).
    t_wall, _ = series[names["position"][0]]

    def on_grid(name: str) -> np.ndarray:
        t, v = series[name]
        out = np.full(len(t_wall), math.nan)
        index = np.searchsorted(t, t_wall)
        hit = (index < len(t)) & (t[np.minimum(index, len(t) - 1)] == t_wall)
        out[hit] = v[index[hit]]
        return out

    reference = np.column_stack([on_grid(n) for n in names["reference"]])
    position = np.column_stack([on_grid(n) for n in names["position"]])
    angles = np.radians(np.column_stack([on_grid(n) for n in names["angles"]]))
    good = np.all(np.isfinite(reference), axis=1) & np.all(np.isfinite(position), axis=1)
    good &= np.all(np.isfinite(angles), axis=1)
    if np.count_nonzero(good) < 2:
        raise IdentificationError(
            f"{source}: no samples with a setpoint, a position and the load angles"
        )
    # The longest stretch of such samples without a gap of more than 0.2 s (the offboard flight).
    t_good = t_wall[good]
    breaks = np.flatnonzero(np.diff(t_good) > 0.2)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(t_good) - 1]])
    longest = int(np.argmax(t_good[ends] - t_good[starts]))
    keep = np.flatnonzero(good)[starts[longest] : ends[longest] + 1]
    t = (t_wall[keep] - t_wall[keep[0]]) * clock_rate
    return _resampled(t, reference[keep], position[keep], angles[keep], source)


def _resampled(
    t: np.ndarray, reference: np.ndarray, position: np.ndarray, angles: np.ndarray, source: str
) -> IdentificationFlight:
    order = np.argsort(t, kind="stable")
    t, reference, position, angles = t[order], reference[order], position[order], angles[order]
    unique = np.concatenate([[True], np.diff(t) > 1e-9])
    t, reference, position, angles = t[unique], reference[unique], position[unique], angles[unique]
    if len(t) < 2:
        raise IdentificationError(f"{source}: fewer than two samples")
    grid = t[0] + np.arange(math.floor((t[-1] - t[0]) / SAMPLE_PERIOD_S) + 1) * SAMPLE_PERIOD_S

    def interp(values: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(grid, t, values[:, i]) for i in range(values.shape[1])])

    return IdentificationFlight(
        grid - grid[0], interp(reference), interp(position), interp(angles), source
    )


# --- the excitation flight ------------------------------------------------------------------

# (north, east) move [m] and its duration [s], each followed by EXCITATION_HOLD_S of hover.
EXCITATION_MOVES = (
    ((1.0, 0.0), 2.5),
    ((0.0, 1.0), 2.5),
    ((-1.0, 0.0), 2.0),
    ((0.0, -1.0), 2.0),
)
EXCITATION_HOLD_S = 3.0


def excitation_trajectory(trajectory_id: str = "identify-excitation") -> SampledTrajectory:
    """Quintic (minimum-jerk) moves of 1 m north, east, south and west, 2.5 s and 2 s long
    (peak acceleration 0.92 and 1.44 m/s^2, about the reference maneuver's: the load swings
    up to about 6 degrees, where the model is linear), each followed by a hover in which the
    load swings freely.
    The acceleration is smooth, so the recorded setpoints' derivatives are its own, and
    every move starts from rest, so the swing of one move decays into the next."""
    dt = SAMPLE_PERIOD_S
    t_parts, p_parts, v_parts, a_parts = [], [], [], []
    start = np.zeros(2)
    t0 = 0.0
    for move, duration in EXCITATION_MOVES:
        n = round(duration / dt)
        tau = np.arange(n) * dt / duration
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / duration
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / duration**2
        d = np.array(move)
        hold = round(EXCITATION_HOLD_S / dt)
        t_parts.append(t0 + np.arange(n + hold) * dt)
        p_parts.append(np.vstack([start + np.outer(s, d), np.tile(start + d, (hold, 1))]))
        v_parts.append(np.vstack([np.outer(ds, d), np.zeros((hold, 2))]))
        a_parts.append(np.vstack([np.outer(dds, d), np.zeros((hold, 2))]))
        start = start + d
        t0 += (n + hold) * dt
    t = np.concatenate([*t_parts, [t0]])
    zero = np.zeros((len(t), 1))

    def three(parts: list[np.ndarray], last: np.ndarray) -> np.ndarray:
        return np.hstack([np.vstack([*parts, last[None, :]]), zero])

    return SampledTrajectory(
        trajectory_id,
        t,
        three(p_parts, start),
        three(v_parts, np.zeros(2)),
        three(a_parts, np.zeros(2)),
    )


def save_excitation(path: Path | str) -> dict[str, Any]:
    """Write the excitation as a trajectory file ``loadlift sitl --trajectory`` flies."""
    from groundstation.learning.flown import FORMAT

    trajectory = excitation_trajectory()
    body = {
        "format": FORMAT,
        "reference": "identification excitation (groundstation.planning.identify)",
        "trajectory": trajectory.to_json(),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(body))
    return {"path": str(path), "duration_s": round(trajectory.duration_s, 2)}


def with_known_reference(
    flight: IdentificationFlight, trajectory: Trajectory
) -> tuple[IdentificationFlight, tuple[np.ndarray, np.ndarray], float]:
    """Replace the recorded setpoints by ``trajectory`` (the one flown), moved to where the
    recording starts and shifted in time onto the recorded setpoints (least squares): the
    exact velocity and acceleration the vehicle sent. Returns the flight, the reference's
    derivatives and the time of the trajectory's start in the flight."""
    from groundstation.planning.evaluate import sample_trajectory

    recorded = flight.reference_ned_m
    offset = recorded[0] - trajectory.sample(0.0).position_ned_m

    def mismatch(t_start: float) -> float:
        p, _, _ = sample_trajectory(trajectory, flight.t_s - t_start)
        return float(np.mean(np.sum((p + offset - recorded) ** 2, axis=1)))

    # The flight may end before the trajectory does (a recording cut short, a telemetry gap).
    candidates = np.arange(0.0, flight.t_s[-1] * 0.9, 0.02)
    best = float(candidates[int(np.argmin([mismatch(c) for c in candidates]))])
    fine = np.arange(best - 0.02, best + 0.02, 0.001)
    best = float(fine[int(np.argmin([mismatch(c) for c in fine]))])
    rms = math.sqrt(mismatch(best))
    if rms > 0.05:
        raise IdentificationError(
            f"{flight.source}: the recorded setpoints are not this trajectory (RMS "
            f"{rms:.3f} m at the best time shift); give the trajectory the flight flew"
        )
    p, v, a = sample_trajectory(trajectory, flight.t_s - best)
    known = replace(flight, reference_ned_m=p + offset)
    return known, (v, a), best


# --- simulation -----------------------------------------------------------------------------


def simulate(
    model: TrackingModel,
    flight: IdentificationFlight,
    delay_s: float = 0.0,
    derivatives: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) predicted position and load angle from the thrust axis, north and east, flying
    the flight's reference delayed by ``delay_s`` from rest at its first measured position."""
    dt = flight.dt_s
    phi, gamma = model.discrete(dt)
    velocity, acceleration = derivatives or flight.reference_derivatives()
    t = flight.t_s
    shifted = t - delay_s
    u = np.empty((len(t), 2, 3))
    for axis in range(2):
        for j, signal in enumerate(
            (flight.reference_ned_m[:, axis], velocity[:, axis], acceleration[:, axis])
        ):
            # Before the flight's start the reference stood at its first value, at rest.
            u[:, axis, j] = np.interp(shifted, t, signal, left=signal[0] if j == 0 else 0.0)
    x = np.zeros((2, TRACK_NX))
    x[:, TRACK_POS] = flight.position_ned_m[0, :2]
    # The reference's start point may differ from the vehicle's: hover there with the integrator
    # holding the offset would need history; start at rest where the vehicle is.
    states = np.empty((len(t), 2, TRACK_NX))
    for k in range(len(t)):
        states[k] = x
        x = x @ phi.T + u[k] @ gamma.T
    position = states[:, :, TRACK_POS]
    angle = states[:, :, TRACK_ANGLE] + states[:, :, TRACK_TILT]
    return position, angle


def measured_axis_angles(flight: IdentificationFlight) -> np.ndarray:
    """(K, 2) the measured load angle towards +north (theta_L) and +east (-phi_L)."""
    return np.column_stack([flight.load_angles_rad[:, 1], -flight.load_angles_rad[:, 0]])


# --- the fit --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Identification:
    """The fitted model and how well it fits. RMS values in metres and degrees."""

    model: TrackingModel
    delay_s: float
    angle_offsets_deg: tuple[float, float]
    position_rms_m: float
    angle_rms_deg: float
    initial_position_rms_m: float
    initial_angle_rms_deg: float
    fitted: tuple[str, ...]
    evaluations: int
    source: str
    samples: int

    def summary(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "samples": self.samples,
            "fitted": list(self.fitted),
            "parameters": {name: round(getattr(self.model, name), 4) for name in self.fitted},
            "delay_s": round(self.delay_s, 4),
            "angle_offsets_deg": [round(v, 4) for v in self.angle_offsets_deg],
            "position_rms_m": round(self.position_rms_m, 5),
            "angle_rms_deg": round(self.angle_rms_deg, 4),
            "initial_position_rms_m": round(self.initial_position_rms_m, 5),
            "initial_angle_rms_deg": round(self.initial_angle_rms_deg, 4),
            "evaluations": self.evaluations,
        }


def identify(
    flight: IdentificationFlight,
    initial: TrackingModel,
    fitted: tuple[str, ...] = FITTED,
    *,
    fit_delay: bool = True,
    derivatives: tuple[np.ndarray, np.ndarray] | None = None,
) -> Identification:
    """Fit ``fitted`` fields of ``initial`` (the plant's masses, cable and drag stay) and the
    reference delay to ``flight`` by least squares on position and load angle."""
    unknown = [name for name in fitted if name not in _BOUNDS]
    if unknown:
        raise IdentificationError(
            f"cannot fit {unknown[0]} (fittable: {', '.join(sorted(_BOUNDS))})"
        )
    if flight.excitation_m() < 0.2:
        raise IdentificationError(
            f"{flight.source}: the reference moves {flight.excitation_m():.2f} m; identification "
            "needs a move of at least 0.2 m (fly the `identify` mission)"
        )
    measured_pos = flight.position_ned_m[:, :2]
    measured_angle = measured_axis_angles(flight)
    n_gain = len(fitted)

    def unpack(p: np.ndarray) -> tuple[TrackingModel, float, np.ndarray]:
        gains = {name: float(math.exp(v)) for name, v in zip(fitted, p[:n_gain], strict=True)}
        delay = float(p[n_gain]) if fit_delay else 0.0
        offsets = p[n_gain + int(fit_delay) :]
        return replace(initial, **gains), delay, offsets

    def residuals(p: np.ndarray) -> np.ndarray:
        model, delay, offsets = unpack(p)
        position, angle = simulate(model, flight, delay, derivatives)
        return np.concatenate(
            [
                ((position - measured_pos) / POSITION_SIGMA_M).ravel(),
                ((angle + offsets - measured_angle) / ANGLE_SIGMA_RAD).ravel(),
            ]
        )

    start = [math.log(getattr(initial, name)) for name in fitted]
    low = [math.log(_BOUNDS[name][0]) for name in fitted]
    high = [math.log(_BOUNDS[name][1]) for name in fitted]
    start = [min(max(s, lo + 1e-6), hi - 1e-6) for s, lo, hi in zip(start, low, high, strict=True)]
    if fit_delay:
        start, low, high = [*start, 0.02], [*low, 0.0], [*high, MAX_DELAY_S]
    angle0 = np.mean(measured_angle[: max(1, round(1.0 / flight.dt_s))], axis=0)
    start += list(angle0)
    low += [-0.1, -0.1]
    high += [0.1, 0.1]
    p0 = np.array(start)
    r0 = residuals(p0)
    result = least_squares(
        residuals, p0, bounds=(np.array(low), np.array(high)), x_scale="jac", max_nfev=400
    )
    model, delay, offsets = unpack(result.x)
    k = len(flight.t_s)

    def rms(r: np.ndarray) -> tuple[float, float]:
        pos = r[: 2 * k] * POSITION_SIGMA_M
        ang = r[2 * k :] * ANGLE_SIGMA_RAD
        return float(np.sqrt(np.mean(pos**2))), math.degrees(float(np.sqrt(np.mean(ang**2))))

    pos_rms, ang_rms = rms(result.fun)
    pos0, ang0 = rms(r0)
    return Identification(
        model=model,
        delay_s=delay,
        angle_offsets_deg=(math.degrees(offsets[0]), math.degrees(offsets[1])),
        position_rms_m=pos_rms,
        angle_rms_deg=ang_rms,
        initial_position_rms_m=pos0,
        initial_angle_rms_deg=ang0,
        fitted=tuple(fitted),
        evaluations=int(result.nfev),
        source=flight.source,
        samples=k,
    )


# --- the model file -------------------------------------------------------------------------


def save_model(identification: Identification, path: Path | str) -> dict[str, Any]:
    """Write the model file; returns what it wrote."""
    document = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "model": {f.name: getattr(identification.model, f.name) for f in fields(TrackingModel)},
        "identification": identification.summary(),
    }
    Path(path).write_text(json.dumps(document, indent=2) + "\n")
    return document


def model_document(model: TrackingModel) -> dict[str, Any]:
    return {"format": MODEL_FORMAT, "version": MODEL_VERSION, "model": asdict(model)}


def load_model(path: Path | str) -> TrackingModel:
    """Read and check a model file; every error names the file and the field."""
    source = str(path)
    try:
        document = json.loads(Path(path).read_text())
    except OSError as error:
        raise IdentificationError(f"{source}: cannot read ({error.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise IdentificationError(f"{source}: not valid JSON ({error})") from None
    return parse_model(document, source)


def parse_model(document: object, source: str) -> TrackingModel:
    if not isinstance(document, dict):
        raise IdentificationError(f"{source}: must be a JSON object")
    if document.get("format") != MODEL_FORMAT:
        raise IdentificationError(
            f"{source}: format: must be {MODEL_FORMAT!r}, got {document.get('format')!r}"
        )
    if document.get("version") != MODEL_VERSION:
        raise IdentificationError(
            f"{source}: version: must be {MODEL_VERSION}, got {document.get('version')!r}"
        )
    unknown = sorted(set(document) - {"format", "version", "model", "identification"})
    if unknown:
        raise IdentificationError(f"{source}: {unknown[0]}: unknown key")
    model = document.get("model")
    if not isinstance(model, dict):
        raise IdentificationError(f"{source}: model: must be an object of the model's fields")
    names = [f.name for f in fields(TrackingModel)]
    unknown = sorted(set(model) - set(names))
    if unknown:
        raise IdentificationError(
            f"{source}: model.{unknown[0]}: unknown field (known: {', '.join(names)})"
        )
    values: dict[str, float] = {}
    for name in names:
        if name not in model:
            raise IdentificationError(f"{source}: model.{name}: missing")
        value = model[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise IdentificationError(f"{source}: model.{name}: must be a number, got {value!r}")
        low, high = FIELD_RANGES[name]
        if not (math.isfinite(value) and low <= value <= high):
            raise IdentificationError(
                f"{source}: model.{name}: must be finite and in [{low}, {high}], got {value!r}"
            )
        values[name] = float(value)
    tracking = TrackingModel(**values)
    if np.max(np.real(tracking.poles())) >= 0.0:
        raise IdentificationError(
            f"{source}: model: the closed loop is unstable (pole real part "
            f"{np.max(np.real(tracking.poles())):.3f} 1/s); not a model of a flying vehicle"
        )
    return tracking
