"""A simulated vehicle: the plant with the PX4-like controller in the loop, stepped in chunks."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sim_link.autopilot import controller as ctl
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import Load, QuadrotorParams, SlungLoad
from sim_link.physics.plant import Plant, VehicleState


class SimulatedVehicle:
    """Plant + cascade controller. ``advance`` runs the fused compiled loop."""

    def __init__(
        self,
        params: QuadrotorParams,
        load: Load | None = None,
        cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
        gains: ctl.ControllerGains | None = None,
        dt_s: float = 0.001,
        *,
        ground_z_ned_m: float | None = 0.0,
    ) -> None:
        self.plant = Plant(params, load, cog_offset_m, dt_s, ground_z_ned_m=ground_z_ned_m)
        self.gains = gains or ctl.ControllerGains()
        self.controller_params = ctl.pack_controller(params, self.gains)
        # Like setting PX4's hover thrust for the loaded vehicle: the model mass includes the load.
        if isinstance(load, SlungLoad):
            self.controller_params[ctl.C_MASS] = params.mass_kg + load.mass_kg
        else:
            self.controller_params[ctl.C_MASS] = self.plant.param_vector[dyn.P_MASS]
        self.decimation = max(1, round(1.0 / (self.gains.rate_hz * dt_s)))
        self.controller_state = ctl.new_controller_state()
        self.setpoint = ctl.new_setpoint(ctl.SetpointMode.MOTORS_OFF)
        self._step_index = 0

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
        self._step_index = ctl.run_closed_loop(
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
        self.plant.set_cog_offset(cog_offset_m)


class BatchRollout:
    """Many independent closed-loop vehicles flying sampled references, in parallel.

    For planners and learners: ``fly(references)`` takes (batch, samples, NSP) setpoint vectors
    (see ``trajectory_setpoints``), holds each for ``sample_period_s`` and returns the log
    (batch, samples, NLOG) of the state after each sample.
    """

    def __init__(
        self,
        params: QuadrotorParams,
        load: Load | None = None,
        cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
        gains: ctl.ControllerGains | None = None,
        dt_s: float = 0.001,
        sample_period_s: float = 0.02,
    ) -> None:
        self._template = SimulatedVehicle(params, load, cog_offset_m, gains, dt_s)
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
        ctl.track_batch(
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
