"""Self-tuning of the baseline controllers (Palunko section 3.3, figure 3.7).

Starting from a stable design, the gains are tuned axis by axis to minimize the integral of the
absolute tracking error of a step response, J = int |e| dt (Palunko eq. 3.5), with SciPy's Powell
method under bounds. Inner loops first (roll, pitch, yaw attitude steps in ATTITUDE mode), then
the outer ones (x, y, z position steps), so each stage sees the loops it sits on already tuned;
the jump in the cost when the next axis starts is Palunko's "hybrid behaviour". Stability is
kept twice: the bounds keep every loop a lead network (pole above zero) or a positive PID within
a factor of the initial design, and after each stage the closed-loop eigenvalues at hover
(``stability.hover_eigenvalues``) must all have negative real parts, else the stage is undone.

``tune("lead-lag")`` tunes the six lead-lag loops (gain, zero, pole each); ``tune("cascade")``
the PX4 cascade in four stages (roll/pitch attitude + rate PID, yaw, x/y position + velocity
PID, z), in the units of ``ControllerGains``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from sim_link.analysis import scenarios
from sim_link.analysis.stability import hover_eigenvalues
from sim_link.autopilot import controller as ctl
from sim_link.autopilot import laws
from sim_link.autopilot.laws import ControllerKind, LawGains
from sim_link.autopilot.lead_lag import LeadLag, LeadLagGains
from sim_link.physics.params import hummingbird

TUNABLE = (ControllerKind.LEAD_LAG, ControllerKind.CASCADE)
SAMPLE_PERIOD_S = 0.004  # the controller period: one log row per tick
DIVERGED_COST = 1e3  # J of a step response that blew up (NaN or error > 10 x the step)


@dataclass(frozen=True)
class StepSpec:
    """A step response: ``axis`` 0-2 roll/pitch/yaw (ATTITUDE mode) or position x/y/z."""

    name: str
    attitude: bool
    axis: int
    amplitude: float  # rad or m (NED: z negative is up)
    duration_s: float


STEPS = {
    "roll": StepSpec("roll", True, 0, 0.2, 1.5),
    "pitch": StepSpec("pitch", True, 1, 0.2, 1.5),
    "yaw": StepSpec("yaw", True, 2, 0.5, 3.0),
    "x": StepSpec("x", False, 0, 1.0, 6.0),
    "y": StepSpec("y", False, 1, 1.0, 6.0),
    "z": StepSpec("z", False, 2, -0.5, 5.0),
}


def _step_references(spec: StepSpec, altitude_m: float) -> np.ndarray:
    samples = round(spec.duration_s / SAMPLE_PERIOD_S)
    if spec.attitude:
        angles = [0.0, 0.0, 0.0]
        angles[spec.axis] = spec.amplitude
        sp = ctl.new_setpoint(ctl.SetpointMode.ATTITUDE)
        cr, sr = math.cos(angles[0] / 2), math.sin(angles[0] / 2)
        cp, sp_ = math.cos(angles[1] / 2), math.sin(angles[1] / 2)
        cy, sy = math.cos(angles[2] / 2), math.sin(angles[2] / 2)
        sp[ctl.SP_QUAT : ctl.SP_QUAT + 4] = (
            cr * cp * cy + sr * sp_ * sy,
            sr * cp * cy - cr * sp_ * sy,
            cr * sp_ * cy + sr * cp * sy,
            cr * cp * sy - sr * sp_ * cy,
        )
        hover = hummingbird.mass_kg * 9.80665 / hummingbird.max_total_thrust_n
        sp[ctl.SP_THRUST] = hover / (math.cos(angles[0]) * math.cos(angles[1]))
    else:
        sp = scenarios.hover_setpoint(altitude_m)
        sp[ctl.SP_POS + spec.axis] += spec.amplitude
    return np.tile(sp, (1, samples, 1))


def _euler(quaternions: np.ndarray) -> np.ndarray:
    w, x, y, z = (quaternions[..., i] for i in range(4))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def step_cost(
    controller: ControllerKind | str,
    spec: StepSpec,
    *,
    gains: ctl.ControllerGains | None = None,
    law_gains: LawGains | None = None,
    altitude_m: float = scenarios.HOVER_ALTITUDE_M,
) -> float:
    """J = int |e| dt of one step response from hover (free air)."""
    vehicle = scenarios.hovering_vehicle(
        controller, None, gains=gains, law_gains=law_gains, altitude_m=altitude_m
    )
    references = _step_references(spec, altitude_m)
    log = np.empty((1, references.shape[1], ctl.NLOG))
    steps = round(SAMPLE_PERIOD_S / vehicle.dt_s)
    laws.track_batch(
        vehicle.state_vector[None, :].copy(),
        vehicle.plant.param_vector[None, :],
        vehicle.controller_params,
        references,
        steps,
        vehicle.dt_s,
        vehicle.decimation,
        log,
    )
    if spec.attitude:
        actual = _euler(log[0, :, ctl.LOG_QUAT : ctl.LOG_QUAT + 4])[:, spec.axis]
        target = spec.amplitude
    else:
        actual = log[0, :, ctl.LOG_POS + spec.axis]
        target = references[0, 0, ctl.SP_POS + spec.axis]
    error = np.abs(target - actual)
    if not np.all(np.isfinite(error)) or float(np.max(error)) > 10 * abs(spec.amplitude):
        return DIVERGED_COST
    return float(np.sum(error) * SAMPLE_PERIOD_S)


@dataclass(frozen=True)
class _Stage:
    """One axis of the tuning: which steps it scores and how a vector maps to gains."""

    name: str
    steps: tuple[str, ...]
    initial: Callable[[Any], np.ndarray]  # gains -> parameter vector (log space)
    bounds: Callable[[np.ndarray], list[tuple[float, float]]]
    apply: Callable[[Any, np.ndarray], Any]  # (gains, vector) -> gains
    values: Callable[[Any], dict[str, float]]  # the tuned gains of this stage, by name


def _lead_lag_stage(loop: str) -> _Stage:
    def initial(g: LeadLagGains) -> np.ndarray:
        ll = getattr(g, loop)
        return np.log([ll.gain, ll.zero_rad_s, ll.pole_rad_s / ll.zero_rad_s])

    def bounds(v0: np.ndarray) -> list[tuple[float, float]]:
        spread = math.log(3.0)
        return [
            (v0[0] - spread, v0[0] + spread),
            (v0[1] - spread, v0[1] + spread),
            (math.log(2.0), math.log(30.0)),  # pole/zero: a lead network with phase lead
        ]

    def apply(g: LeadLagGains, v: np.ndarray) -> LeadLagGains:
        gain, zero, ratio = np.exp(v)
        loops: dict[str, Any] = {loop: LeadLag(float(gain), float(zero), float(zero * ratio))}
        return dataclasses.replace(g, **loops)

    def values(g: LeadLagGains) -> dict[str, float]:
        return {f"{loop}.{k}": v for k, v in dataclasses.asdict(getattr(g, loop)).items()}

    return _Stage(
        loop,
        (loop,),
        initial,
        bounds,
        apply,
        values,
    )


def _cascade_stage(name: str, steps: tuple[str, ...], fields: tuple[str, ...]) -> _Stage:
    # "attitude_p_roll" also sets attitude_p_pitch: roll and pitch share the rate gains.
    def initial(g: ctl.ControllerGains) -> np.ndarray:
        return np.log([getattr(g, f) for f in fields])

    def bounds(v0: np.ndarray) -> list[tuple[float, float]]:
        spread = math.log(3.0)
        return [(v - spread, v + spread) for v in v0]

    def apply(g: ctl.ControllerGains, v: np.ndarray) -> ctl.ControllerGains:
        values = {f: float(x) for f, x in zip(fields, np.exp(v), strict=True)}
        if "attitude_p_roll" in values:
            values["attitude_p_pitch"] = values["attitude_p_roll"]
        return dataclasses.replace(g, **values)

    def values(g: ctl.ControllerGains) -> dict[str, float]:
        return {f: float(getattr(g, f)) for f in fields}

    return _Stage(name, steps, initial, bounds, apply, values)


def _stages(kind: ControllerKind) -> list[_Stage]:
    if kind == ControllerKind.LEAD_LAG:
        return [_lead_lag_stage(loop) for loop in ("roll", "pitch", "yaw", "x", "y", "z")]
    return [
        _cascade_stage(
            "roll_pitch",
            ("roll", "pitch"),
            ("attitude_p_roll", "rate_p_roll_pitch", "rate_i_roll_pitch", "rate_d_roll_pitch"),
        ),
        _cascade_stage("yaw", ("yaw",), ("attitude_p_yaw", "rate_p_yaw", "rate_i_yaw")),
        _cascade_stage(
            "xy",
            ("x", "y"),
            ("position_p_xy", "velocity_p_xy", "velocity_i_xy", "velocity_d_xy"),
        ),
        _cascade_stage("z", ("z",), ("position_p_z", "velocity_p_z", "velocity_i_z")),
    ]


def _split(kind: ControllerKind, gains: Any) -> tuple[ctl.ControllerGains | None, LawGains | None]:
    return (gains, None) if kind == ControllerKind.CASCADE else (None, gains)


def _gains_dict(gains: Any) -> dict[str, Any]:
    return dataclasses.asdict(gains)


def tune(
    controller: ControllerKind | str = ControllerKind.LEAD_LAG,
    *,
    axes: Sequence[str] | None = None,
    initial_gains: ctl.ControllerGains | LeadLagGains | None = None,
    max_evaluations_per_axis: int = 60,
    output_path: str | Path | None = None,
) -> dict[str, Any]:
    """Tune ``controller`` (lead-lag or cascade) axis by axis; see the module docstring.

    ``axes`` picks stages by name (lead-lag: roll, pitch, yaw, x, y, z; cascade: roll_pitch,
    yaw, xy, z), all by default, always in the inner-to-outer order. Returns the cost before and
    after (J summed over every step of the tuned axes), per-axis details, the tuned gains, and
    whether the tuned closed loop is stable at hover. With ``output_path`` the gains are also
    written there as JSON (``{"controller": ..., "gains": {...}}``, see ``load_gains``).
    """
    kind = ControllerKind.parse(controller)
    if kind not in TUNABLE:
        raise ValueError(f"tune supports {', '.join(k.value for k in TUNABLE)}; got {kind.value}")
    if max_evaluations_per_axis < 1:
        raise ValueError(f"max_evaluations_per_axis must be >= 1, got {max_evaluations_per_axis}")
    stages = _stages(kind)
    if axes is not None:
        wanted = list(axes)
        known = [s.name for s in stages]
        unknown = [a for a in wanted if a not in known]
        if unknown:
            raise ValueError(
                f"unknown axis {', '.join(unknown)} for {kind.value}; known: {', '.join(known)}"
            )
        stages = [s for s in stages if s.name in wanted]
    if initial_gains is None:
        gains: Any = ctl.ControllerGains() if kind == ControllerKind.CASCADE else LeadLagGains()
    else:
        expected = ctl.ControllerGains if kind == ControllerKind.CASCADE else LeadLagGains
        if not isinstance(initial_gains, expected):
            raise ValueError(f"initial_gains for {kind.value} must be {expected.__name__}")
        gains = initial_gains
    initial = gains

    def cost_of(g: Any, steps: Sequence[str]) -> float:
        cascade_gains, law_gains = _split(kind, g)
        return sum(
            step_cost(kind, STEPS[s], gains=cascade_gains, law_gains=law_gains) for s in steps
        )

    def max_real_part(g: Any) -> float:
        cascade_gains, law_gains = _split(kind, g)
        lin = hover_eigenvalues(kind, None, gains=cascade_gains, law_gains=law_gains)
        return lin.max_real_part if lin.equilibrium_found else math.inf

    all_steps = [s for stage in stages for s in stage.steps]
    cost_before = cost_of(initial, all_steps)
    details = []
    for stage in stages:
        v0 = stage.initial(gains)
        bounds = stage.bounds(v0)
        v0 = np.clip(v0, [b[0] for b in bounds], [b[1] for b in bounds])
        before = cost_of(gains, stage.steps)
        evaluations = 0

        def objective(v: np.ndarray, stage: _Stage = stage, base: Any = gains) -> float:
            nonlocal evaluations
            evaluations += 1
            try:
                candidate = stage.apply(base, v)
            except ValueError:
                return DIVERGED_COST  # outside what the gains accept
            return cost_of(candidate, stage.steps)

        result = minimize(
            objective,
            v0,
            method="Powell",
            bounds=bounds,
            options={"maxfev": max_evaluations_per_axis, "xtol": 1e-2, "ftol": 1e-3},
        )
        candidate = stage.apply(gains, result.x)
        after = cost_of(candidate, stage.steps)
        stability = max_real_part(candidate)
        accepted = after < before and stability < 0.0
        previous = gains
        if accepted:
            gains = candidate
        details.append(
            {
                "axis": stage.name,
                "steps": list(stage.steps),
                "gains_before": {k: round(v, 6) for k, v in stage.values(previous).items()},
                "gains_after": {k: round(v, 6) for k, v in stage.values(gains).items()},
                "cost_before": round(before, 6),
                "cost_after": round(after if accepted else before, 6),
                "evaluations": evaluations,
                "accepted": accepted,
                "max_real_part": round(stability, 6) if math.isfinite(stability) else None,
            }
        )
    cost_after = cost_of(gains, all_steps)
    final_stability = max_real_part(gains)
    output: dict[str, Any] = {
        "controller": kind.value,
        "axes": details,
        "cost_before": round(cost_before, 6),
        "cost_after": round(cost_after, 6),
        "stable": bool(final_stability < 0.0),
        "max_real_part": round(final_stability, 6) if math.isfinite(final_stability) else None,
        "gains": _gains_dict(gains),
    }
    if output_path is not None:
        Path(output_path).write_text(
            json.dumps({"controller": kind.value, "gains": output["gains"]}, indent=2) + "\n"
        )
        output["output"] = str(output_path)
    return output


def load_gains(path: str | Path) -> tuple[ControllerKind, ctl.ControllerGains | LawGains]:
    """Read a gains file written by ``tune`` (``{"controller": ..., "gains": {...}}``)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: cannot read gains: {error}") from None
    try:
        return laws.gains_from_dict(data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
