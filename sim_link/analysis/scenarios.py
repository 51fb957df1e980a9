"""The CoG scenarios of Palunko's chapter 4, shared by the analyses.

- A slipping battery: hovering at 1.5 m, the vehicle's CoG steps from the origin to
  ``SLIPPED_BATTERY_COG_M`` = (2, 2, 0) cm at t = 5 s.
- A fixed load gripped off-centre (``OFF_CENTRE_FIXED_LOAD``: 0.1 kg at (3, -3, 5) cm), carried
  from the start, with the battery slipping on top.
- The suspended reference load (0.1 kg on 0.6 m) with the battery slipping.

Analyses fly in free air (no ground) so that a diverging controller shows as divergence.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.laws import ControllerKind, LawGains
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import (
    REFERENCE_SLUNG_LOAD,
    FixedLoad,
    Load,
    LoadKind,
    QuadrotorParams,
    hummingbird,
)

SLIPPED_BATTERY_COG_M = (0.02, 0.02, 0.0)
OFF_CENTRE_FIXED_LOAD = FixedLoad(mass_kg=0.1, position_frd_m=(0.03, -0.03, 0.05))
HOVER_ALTITUDE_M = 1.5


def parse_load(load: LoadKind | str) -> LoadKind:
    if isinstance(load, LoadKind):
        return load
    try:
        return LoadKind(load)
    except ValueError:
        known = ", ".join(k.value for k in LoadKind)
        raise ValueError(f"load must be one of {known}; got {load!r}") from None


def scenario_load(load: LoadKind | str) -> Load | None:
    """The load of a scenario: none, the off-centre fixed load, or the reference slung load."""
    kind = parse_load(load)
    if kind == LoadKind.FIXED:
        return OFF_CENTRE_FIXED_LOAD
    if kind == LoadKind.SLUNG:
        return REFERENCE_SLUNG_LOAD
    return None


def hover_setpoint(altitude_m: float = HOVER_ALTITUDE_M, yaw_rad: float = 0.0) -> np.ndarray:
    sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
    sp[ctl.SP_POS : ctl.SP_POS + 3] = (0.0, 0.0, -altitude_m)
    sp[ctl.SP_YAW] = yaw_rad
    return sp


def hovering_vehicle(
    controller: ControllerKind | str,
    load: Load | None = None,
    *,
    params: QuadrotorParams = hummingbird,
    cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
    gains: ctl.ControllerGains | None = None,
    law_gains: LawGains | None = None,
    altitude_m: float = HOVER_ALTITUDE_M,
    model_params: QuadrotorParams | None = None,
) -> SimulatedVehicle:
    """A vehicle in free air at ``altitude_m``, level, rotors at hover speed, load hanging still.

    ``model_params`` is the controller's nominal model when it differs from the plant (the
    stability grid varies the plant's inertia but not the controller's).
    """
    vehicle = SimulatedVehicle(
        params,
        load,
        cog_offset_m,
        gains,
        controller=controller,
        law_gains=law_gains,
        ground_z_ned_m=None,
    )
    if model_params is not None:
        vehicle.controller_params[ctl.C_INERTIA : ctl.C_INERTIA + 3] = model_params.inertia_kg_m2
    vehicle.reset((0.0, 0.0, -altitude_m))
    vehicle.state_vector[dyn.ROTOR0 : dyn.ROTOR0 + 4] = vehicle.plant.hover_rotor_speed_rad_s()
    vehicle.set_setpoint(hover_setpoint(altitude_m))
    return vehicle
