"""Selectable flight-control laws behind one compiled interface.

- ``cascade``: PX4's cascade (position P, velocity PID, attitude P, rate PID), the default
  (``controller``).
- ``lead-lag``: Palunko's cascade of lead-lag (PD) loops, no integrators (section 3.1;
  ``lead_lag``).
- ``fl``: input-output feedback linearization on (z, roll, pitch, yaw) with an outer x/y
  cascade, on the nominal model (section 3.2; ``feedback_linearization``).
- ``adaptive-fl``: the same with the model-reference CoG update law (section 4.2).

Every law has the contract of ``controller.controller_update``: read the state ``x`` and the
setpoint ``sp``, update the controller state ``cs``, write four rotor speed commands into
``cs[CS_WCMD:CS_WCMD+4]``. The law is chosen by the parameter vector (``L_KIND``), so
``run_closed_loop`` and ``track_batch`` here fly any of them.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np
from numba import njit, prange

from sim_link.autopilot import controller as ctl
from sim_link.autopilot import feedback_linearization as fl
from sim_link.autopilot import law_common as lc
from sim_link.autopilot import lead_lag
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import QuadrotorParams

LawGains = lead_lag.LeadLagGains | fl.FeedbackLinearizationGains | fl.AdaptiveFlGains


class ControllerKind(enum.Enum):
    """The flight-control law of a simulated vehicle (``--controller``)."""

    CASCADE = "cascade"
    LEAD_LAG = "lead-lag"
    FL = "fl"
    ADAPTIVE_FL = "adaptive-fl"

    @property
    def code(self) -> int:
        """The law's number in the compiled parameter vector."""
        return _CODES[self]

    @classmethod
    def parse(cls, value: ControllerKind | str) -> ControllerKind:
        if isinstance(value, ControllerKind):
            return value
        try:
            return cls(value)
        except ValueError:
            known = ", ".join(k.value for k in cls)
            raise ValueError(f"controller must be one of {known}; got {value!r}") from None

    def default_gains(self) -> LawGains | None:
        if self == ControllerKind.LEAD_LAG:
            return lead_lag.LeadLagGains()
        if self == ControllerKind.FL:
            return fl.FeedbackLinearizationGains()
        if self == ControllerKind.ADAPTIVE_FL:
            return fl.AdaptiveFlGains()
        return None


_CODES = {
    ControllerKind.CASCADE: lc.KIND_CASCADE,
    ControllerKind.LEAD_LAG: lc.KIND_LEAD_LAG,
    ControllerKind.FL: lc.KIND_FL,
    ControllerKind.ADAPTIVE_FL: lc.KIND_ADAPTIVE_FL,
}
_GAIN_TYPES: dict[ControllerKind, type | None] = {
    ControllerKind.CASCADE: None,
    ControllerKind.LEAD_LAG: lead_lag.LeadLagGains,
    ControllerKind.FL: fl.FeedbackLinearizationGains,
    ControllerKind.ADAPTIVE_FL: fl.AdaptiveFlGains,
}

NC_LAW = lc.NC_LAW
NCS_LAW = lc.NCS_LAW


def pack_law(
    kind: ControllerKind,
    params: QuadrotorParams,
    gains: ctl.ControllerGains,
    law_gains: LawGains | None = None,
    *,
    mass_model_kg: float | None = None,
    body_mass_kg: float | None = None,
) -> np.ndarray:
    """The extended parameter vector: the cascade's (mixer, limits, nominal model) + the law's.

    ``mass_model_kg`` is the mass the thrust is computed for (vehicle + loads, like PX4's hover
    thrust); ``body_mass_kg`` the rigid-body mass that carries the CoG offset (vehicle + a fixed
    load). Both default to the vehicle's mass. The nominal model always has the CoG at the origin.
    """
    expected = _GAIN_TYPES[kind]
    if law_gains is None:
        law_gains = kind.default_gains()
    elif expected is None or not isinstance(law_gains, expected):
        wanted = "no law gains" if expected is None else expected.__name__
        raise ValueError(f"controller {kind.value} takes {wanted}, got {type(law_gains).__name__}")
    c = np.zeros(NC_LAW)
    c[: ctl.NC] = ctl.pack_controller(params, gains)
    if mass_model_kg is not None:
        c[ctl.C_MASS] = mass_model_kg
    c[lc.L_KIND] = kind.code
    c[lc.L_BODY_MASS] = params.mass_kg if body_mass_kg is None else body_mass_kg
    c[lc.L_DAMP_LIN : lc.L_DAMP_LIN + 3] = params.linear_damping_n_s_m
    c[lc.L_DAMP_ANG : lc.L_DAMP_ANG + 3] = params.angular_damping_n_m_s
    c[lc.L_ERR_MAX_XY] = 2.0
    c[lc.L_ERR_MAX_Z] = 2.0
    if isinstance(law_gains, lead_lag.LeadLagGains):
        lead_lag.pack(c, law_gains)
    elif isinstance(law_gains, fl.FeedbackLinearizationGains | fl.AdaptiveFlGains):
        fl.pack(c, law_gains)
    return c


def _floats(owner: str, cls: type, values: Any) -> dict[str, float]:
    if not isinstance(values, dict):
        raise ValueError(f"{owner} gains must be an object")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"unknown {owner} gain(s): {', '.join(sorted(unknown))}")
    try:
        return {k: float(v) for k, v in values.items()}
    except (TypeError, ValueError):
        raise ValueError(f"{owner} gains must be numbers") from None


def gains_from_dict(data: Any) -> tuple[ControllerKind, ctl.ControllerGains | LawGains]:
    """Gains from ``{"controller": ..., "gains": {...}}`` (the file ``tune`` writes; field
    names as the gain dataclasses). Unknown fields and bad values raise ``ValueError``."""
    if not isinstance(data, dict) or "controller" not in data or "gains" not in data:
        raise ValueError('expected {"controller": ..., "gains": {...}}')
    kind = ControllerKind.parse(data["controller"])
    values = data["gains"]
    try:
        if kind == ControllerKind.CASCADE:
            return kind, ctl.ControllerGains(**_floats("cascade", ctl.ControllerGains, values))
        if kind == ControllerKind.LEAD_LAG:
            if not isinstance(values, dict):
                raise ValueError("lead-lag gains must be an object")
            return kind, lead_lag.LeadLagGains.from_dict(values)
        if kind == ControllerKind.FL:
            cls = fl.FeedbackLinearizationGains
            return kind, cls(**_floats("feedback-linearization", cls, values))
        if not isinstance(values, dict):
            raise ValueError("adaptive-fl gains must be an object")
        known = {f.name for f in dataclasses.fields(fl.AdaptiveFlGains)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown adaptive-fl gain(s): {', '.join(sorted(unknown))}")
        fields: dict[str, Any] = dict(values)
        if "feedback" in fields:
            cls = fl.FeedbackLinearizationGains
            fields["feedback"] = cls(**_floats("feedback-linearization", cls, fields["feedback"]))
        return kind, fl.AdaptiveFlGains(**fields)
    except TypeError as error:
        raise ValueError(str(error)) from None


def new_law_state() -> np.ndarray:
    return np.zeros(NCS_LAW)


def cog_estimate(cs: np.ndarray) -> tuple[float, float, float]:
    """The adaptive law's CoG estimate r_G hat, body FRD [m]."""
    e = cs[lc.LS_COG_EST : lc.LS_COG_EST + 3]
    return (float(e[0]), float(e[1]), float(e[2]))


@njit(cache=True)
def update(x: np.ndarray, cs: np.ndarray, c: np.ndarray, sp: np.ndarray, dt: float) -> None:
    """One tick of the law selected by ``c[L_KIND]``."""
    kind = int(c[lc.L_KIND])
    if kind == lc.KIND_LEAD_LAG:
        lead_lag.update(x, cs, c, sp, dt)
    elif kind == lc.KIND_FL:
        fl.update(x, cs, c, sp, dt, False)
    elif kind == lc.KIND_ADAPTIVE_FL:
        fl.update(x, cs, c, sp, dt, True)
    else:
        ctl.controller_update(x, cs, c, sp, dt)


@njit(cache=True)
def run_closed_loop(
    x: np.ndarray,
    p: np.ndarray,
    cs: np.ndarray,
    c: np.ndarray,
    sp: np.ndarray,
    n_steps: int,
    dt: float,
    decimation: int,
    step_index: int,
) -> int:
    """Advance plant and law ``n_steps`` plant steps; the law runs every ``decimation`` steps.
    Returns the new global step index (keeps the controller phase)."""
    wcmd = np.empty(4)
    for k in range(n_steps):
        if (step_index + k) % decimation == 0:
            update(x, cs, c, sp, dt * decimation)
        for i in range(4):
            wcmd[i] = cs[ctl.CS_WCMD + i]
        dyn.rk4_step(x, p, dyn.INPUT_MOTORS, wcmd, dt)
    return step_index + n_steps


@njit(cache=True)
def _track_one(
    x: np.ndarray,
    p: np.ndarray,
    c: np.ndarray,
    references: np.ndarray,
    steps_per_sample: int,
    dt: float,
    decimation: int,
    log: np.ndarray,
) -> None:
    # Own function so each parallel rollout allocates its own work arrays (prange may hoist
    # allocations written in its body and share them between threads).
    cs = np.zeros(NCS_LAW)
    pos = np.empty(3)
    vel = np.empty(3)
    step = 0
    for k in range(references.shape[0]):
        step = run_closed_loop(x, p, cs, c, references[k], steps_per_sample, dt, decimation, step)
        ctl.write_log_row(x, p, log[k], pos, vel)


@njit(cache=True, parallel=True)
def track_batch(
    x0: np.ndarray,
    p: np.ndarray,
    c: np.ndarray,
    references: np.ndarray,
    steps_per_sample: int,
    dt: float,
    decimation: int,
    log: np.ndarray,
) -> None:
    """Fly ``references[b, k]`` (setpoint vectors) on independent copies of the plant, in
    parallel. ``x0`` (batch, NX) is advanced in place; each sample is held for
    ``steps_per_sample`` plant steps and the state after it goes to ``log[b, k]`` (LOG_*
    columns of ``controller``). ``p`` is (1, NP) shared or (batch, NP); ``c`` from ``pack_law``."""
    batch = x0.shape[0]
    stride = 0 if p.shape[0] == 1 else 1
    for b in prange(batch):
        _track_one(x0[b], p[b * stride], c, references[b], steps_per_sample, dt, decimation, log[b])
