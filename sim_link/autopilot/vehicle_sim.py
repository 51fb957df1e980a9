"""A simulated vehicle: the plant with a flight-control law in the loop, stepped in chunks.

The law is the PX4-like cascade unless ``controller`` selects another (``laws.ControllerKind``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sim_link.autopilot import controller as ctl
from sim_link.autopilot import laws
from sim_link.autopilot.laws import ControllerKind, LawGains
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import Load, QuadrotorParams, SlungLoad
from sim_link.physics.plant import Plant, VehicleState
from sim_link.physics.shared_payload import CableSample


class SimulatedVehicle:
    """Plant + flight-control law (the cascade by default). ``advance`` runs the fused compiled
    loop.

    ``gains`` are the cascade's (also the limits, mixer and attitude/rate loops the other laws
    fall back on); ``law_gains`` those of the selected law (its defaults when None). Every law
    knows the mass it carries (the vehicle and any load, as PX4's hover thrust does; plus
    ``carried_mass_kg``, a share of a payload on an external cable) but models the CoG at the
    body origin.
    """

    def __init__(
        self,
        params: QuadrotorParams,
        load: Load | None = None,
        cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
        gains: ctl.ControllerGains | None = None,
        dt_s: float = 0.001,
        *,
        ground_z_ned_m: float | None = 0.0,
        controller: ControllerKind | str = ControllerKind.CASCADE,
        law_gains: LawGains | None = None,
        carried_mass_kg: float = 0.0,
    ) -> None:
        if not (math.isfinite(carried_mass_kg) and carried_mass_kg >= 0.0):
            raise ValueError(f"carried_mass_kg must be finite and >= 0, got {carried_mass_kg!r}")
        self.plant = Plant(params, load, cog_offset_m, dt_s, ground_z_ned_m=ground_z_ned_m)
        self.gains = gains or ctl.ControllerGains()
        self.controller = ControllerKind.parse(controller)
        self.law_gains = law_gains or self.controller.default_gains()
        # Like setting PX4's hover thrust for the loaded vehicle: the model mass includes the load.
        body_mass = float(self.plant.param_vector[dyn.P_MASS])
        mass_model = params.mass_kg + load.mass_kg if isinstance(load, SlungLoad) else body_mass
        mass_model += carried_mass_kg  # a share of a payload carried by several vehicles
        self.controller_params = laws.pack_law(
            self.controller,
            params,
            self.gains,
            self.law_gains,
            mass_model_kg=mass_model,
            body_mass_kg=body_mass,
        )
        self.decimation = max(1, round(1.0 / (self.gains.rate_hz * dt_s)))
        self.controller_state = laws.new_law_state()
        self.setpoint = ctl.new_setpoint(ctl.SetpointMode.MOTORS_OFF)
        self._step_index = 0
        # The vehicle's cable to a shared payload, as its load sensor sees it (PayloadFleet).
        self.cable_sample: CableSample | None = None

    @property
    def dt_s(self) -> float:
        return self.plant.dt_s

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    @property
    def state(self) -> VehicleState:
        return self.plant.state

    @property
    def state_vector(self) -> np.ndarray:
        return self.plant.state_vector

    @property
    def thrust_command_n(self) -> float:
        return float(self.controller_state[ctl.CS_THRUST_N])

    @property
    def cog_estimate_m(self) -> tuple[float, float, float] | None:
        """The adaptive law's CoG estimate r_G hat (body FRD, m); None for the other laws."""
        if self.controller != ControllerKind.ADAPTIVE_FL:
            return None
        return laws.cog_estimate(self.controller_state)

    @property
    def cog_offset_m(self) -> tuple[float, float, float]:
        """The plant's true CoG (vehicle and any fixed load, body FRD, m)."""
        cog = self.plant.param_vector[dyn.P_COG : dyn.P_COG + 3]
        return (float(cog[0]), float(cog[1]), float(cog[2]))

    def reset(
        self, position_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0
    ) -> None:
        q = (math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))
        self.plant.reset(position_ned_m=position_ned_m, quaternion_wxyz=q)
        self.controller_state[:] = 0.0
        self._step_index = 0

    def set_setpoint(self, setpoint: np.ndarray) -> None:
        if setpoint.shape != (ctl.NSP,):
            raise ValueError(f"setpoint must have {ctl.NSP} entries, got {setpoint.shape}")
        self.setpoint[:] = setpoint

    def advance(self, n_steps: int) -> None:
        """Run ``n_steps`` plant steps with the current setpoint."""
        self._step_index = laws.run_closed_loop(
            self.plant.state_vector,
            self.plant.param_vector,
            self.controller_state,
            self.controller_params,
            self.setpoint,
            int(n_steps),
            self.plant.dt_s,
            self.decimation,
            self._step_index,
        )
        self.plant.t_s += n_steps * self.plant.dt_s

    def set_cog_offset(self, cog_offset_m: Sequence[float]) -> None:
        """Move the vehicle's CoG in flight (a slipping battery); the controller is not told."""
        self.plant.set_cog_offset(cog_offset_m)


class BatchRollout:
    """Many independent closed-loop vehicles flying sampled references, in parallel.

    For planners and learners: ``fly(references)`` takes (batch, samples, NSP) setpoint vectors
    (see ``trajectory_setpoints``), holds each for ``sample_period_s`` and returns the log
    (batch, samples, NLOG) of the state after each sample. ``controller`` and ``law_gains`` pick
    the flight-control law as for ``SimulatedVehicle``.
    """

    def __init__(
        self,
        params: QuadrotorParams,
        load: Load | None = None,
        cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
        gains: ctl.ControllerGains | None = None,
        dt_s: float = 0.001,
        sample_period_s: float = 0.02,
        *,
        controller: ControllerKind | str = ControllerKind.CASCADE,
        law_gains: LawGains | None = None,
    ) -> None:
        self._template = SimulatedVehicle(
            params, load, cog_offset_m, gains, dt_s, controller=controller, law_gains=law_gains
        )
        self.controller = self._template.controller
        steps = sample_period_s / dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(
                f"sample_period_s must be a whole multiple of dt_s ({dt_s}), got {sample_period_s}"
            )
        self.steps_per_sample = round(steps)
        self.sample_period_s = sample_period_s
        self.dt_s = dt_s

    def initial_states(
        self, batch: int, position_ned_m: Sequence[float] = (0.0, 0.0, -1.5), hover: bool = True
    ) -> np.ndarray:
        """(batch, NX) copies of a hovering vehicle at ``position_ned_m`` with the load at rest."""
        self._template.reset(position_ned_m)
        x = self._template.plant.state_vector.copy()
        if hover:
            x[dyn.ROTOR0 : dyn.ROTOR0 + 4] = self._template.plant.hover_rotor_speed_rad_s()
        return np.tile(x, (batch, 1))

    def fly(self, references: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        if references.ndim != 3 or references.shape[2] != ctl.NSP:
            raise ValueError(
                f"references must be (batch, samples, {ctl.NSP}), got {references.shape}"
            )
        batch, samples, _ = references.shape
        x = self.initial_states(batch) if x0 is None else np.array(x0, dtype=float)
        log = np.empty((batch, samples, ctl.NLOG))
        laws.track_batch(
            x,
            self._template.plant.param_vector[None, :],
            self._template.controller_params,
            np.ascontiguousarray(references, dtype=float),
            self.steps_per_sample,
            self.dt_s,
            self._template.decimation,
            log,
        )
        return log


def trajectory_setpoints(
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray | None = None,
    acceleration_ned_m_s2: np.ndarray | None = None,
    yaw_rad: float = 0.0,
) -> np.ndarray:
    """(..., samples, NSP) TRAJECTORY setpoints from (..., samples, 3) arrays."""
    position = np.asarray(position_ned_m, dtype=float)
    sp = np.full((*position.shape[:-1], ctl.NSP), np.nan)
    sp[..., ctl.SP_POS : ctl.SP_POS + 3] = position
    if velocity_ned_m_s is not None:
        sp[..., ctl.SP_VEL : ctl.SP_VEL + 3] = velocity_ned_m_s
    if acceleration_ned_m_s2 is not None:
        sp[..., ctl.SP_ACC : ctl.SP_ACC + 3] = acceleration_ned_m_s2
    sp[..., ctl.SP_YAW] = yaw_rad
    sp[..., ctl.SP_THRUST] = 0.0
    sp[..., ctl.SP_MODE] = float(ctl.SetpointMode.TRAJECTORY)
    return sp
