"""Trajectory planners (pure): each returns a ``vehicle.interface`` trajectory."""
