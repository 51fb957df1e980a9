"""Pure physics of the quadrotor-load system (Palunko chapter 2). No sockets, no clocks."""

from sim_link.physics.params import (
    GRAVITY_M_S2,
    PRESETS,
    REFERENCE_SLUNG_LOAD,
    FixedLoad,
    Load,
    QuadrotorParams,
    SlungLoad,
    hummingbird,
    preset,
)
from sim_link.physics.plant import Plant, VehicleState, euler_to_quaternion, quaternion_to_euler

__all__ = [
    "GRAVITY_M_S2",
    "PRESETS",
    "REFERENCE_SLUNG_LOAD",
    "FixedLoad",
    "Load",
    "Plant",
    "QuadrotorParams",
    "SlungLoad",
    "VehicleState",
    "euler_to_quaternion",
    "hummingbird",
    "preset",
    "quaternion_to_euler",
]
