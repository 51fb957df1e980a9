"""The ``[consensus]`` table of a mission and the ``parent`` of each vehicle.

```toml
[consensus]
leader = 1                  # a vehicle id, or "virtual" (the ground station flies it)
s1_m_s2 = 2.4               # eq. 7.4; s1 > s2 + a_max, s2 > a_max
s2_m_s2 = 1.2
leader_max_acceleration_m_s2 = 1.0
boundary_position_m = 3.0   # 0 = the ideal sgn
boundary_velocity_m_s = 4.0
stale_after_s = 0.5

[[vehicles]]
id = 2
parent = 1                  # the in-neighbour it listens to (the leader: b_i = 1)
offset_ned_m = [0.0, 2.0, 0.0]
```

The graph is a directed tree rooted at the leader: every follower names one parent, the
leader none, and following the parents from any vehicle reaches the leader.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

VIRTUAL_LEADER_ID = 200  # the telemetry key the ground station publishes a virtual leader on
_KEYS = {
    "leader",
    "virtual_leader_id",
    "s1_m_s2",
    "s2_m_s2",
    "leader_max_acceleration_m_s2",
    "boundary_position_m",
    "boundary_velocity_m_s",
    "stale_after_s",
}


@dataclass(frozen=True)
class ConsensusSpec:
    leader_id: int  # a vehicle's id, or the virtual leader's key id
    virtual: bool
    s1_m_s2: float
    s2_m_s2: float
    leader_max_acceleration_m_s2: float
    boundary_position_m: float
    boundary_velocity_m_s: float
    stale_after_s: float
    parents: dict[int, int]  # follower id -> parent id (the leader's id for b_i > 0)
    offsets_ned_m: dict[int, tuple[float, float, float]]  # every vehicle's formation offset

    @property
    def followers(self) -> list[int]:
        """In tree order: every parent before its children."""
        order: list[int] = []
        placed = {self.leader_id}
        while len(order) < len(self.parents):
            for child, parent in sorted(self.parents.items()):
                if child not in placed and parent in placed:
                    order.append(child)
                    placed.add(child)
        return order

    def children(self, vehicle_id: int) -> list[int]:
        return sorted(c for c, p in self.parents.items() if p == vehicle_id)


def parse_consensus(
    table: dict[str, Any],
    vehicles: list[tuple[int, int | None, tuple[float, float, float]]],
    fail: Any,
) -> ConsensusSpec:
    """``vehicles``: (id, parent, offset) per mission vehicle. ``fail(where, rule)`` returns the
    mission's error to raise."""
    unknown = sorted(set(table) - _KEYS)
    if unknown:
        raise fail(f"consensus.{unknown[0]}", f"unknown key (allowed: {', '.join(sorted(_KEYS))})")

    def number(name: str, default: float, low: float, high: float) -> float:
        value = table.get(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise fail(f"consensus.{name}", f"must be a number, got {value!r}")
        value = float(value)
        if not (math.isfinite(value) and low <= value <= high):
            raise fail(f"consensus.{name}", f"must be in [{low}, {high}], got {value}")
        return value

    a_max = number("leader_max_acceleration_m_s2", 1.0, 0.0, 50.0)
    s2 = number("s2_m_s2", 1.2, 0.0, 50.0)
    s1 = number("s1_m_s2", 2.4, 0.0, 50.0)
    if not s2 > a_max:
        raise fail("consensus.s2_m_s2", f"must be > leader_max_acceleration_m_s2 ({a_max})")
    if not s1 > s2 + a_max:
        raise fail(
            "consensus.s1_m_s2", f"must be > s2_m_s2 + leader_max_acceleration_m_s2 ({s2 + a_max})"
        )
    ids = [v[0] for v in vehicles]
    leader = table.get("leader", ids[0])
    virtual = leader == "virtual"
    if virtual:
        virtual_id = table.get("virtual_leader_id", VIRTUAL_LEADER_ID)
        if (
            isinstance(virtual_id, bool)
            or not isinstance(virtual_id, int)
            or not 1 <= virtual_id <= 255
            or virtual_id in ids
        ):
            raise fail(
                "consensus.virtual_leader_id",
                "must be an integer in 1..255 that no mission vehicle uses",
            )
        leader_id = virtual_id
    else:
        if isinstance(leader, bool) or not isinstance(leader, int) or leader not in ids:
            raise fail("consensus.leader", f'must be one of the vehicle ids {ids} or "virtual"')
        leader_id = leader
    parents: dict[int, int] = {}
    offsets: dict[int, tuple[float, float, float]] = {}
    for index, (vehicle_id, parent, offset) in enumerate(vehicles):
        where = f"vehicles[{index}].parent"
        offsets[vehicle_id] = offset
        if vehicle_id == leader_id:
            if parent is not None:
                raise fail(where, "the leader has no parent")
            if any(abs(v) > 0.0 for v in offset):
                raise fail(f"vehicles[{index}].offset_ned_m", "the leader's offset must be 0")
            continue
        if parent is None:
            raise fail(
                where, f"missing: every follower names its in-neighbour (leader {leader_id})"
            )
        if parent != leader_id and parent not in ids:
            raise fail(where, f"must be the leader {leader_id} or a vehicle id {ids}, got {parent}")
        if parent == vehicle_id:
            raise fail(where, "a vehicle cannot be its own parent")
        parents[vehicle_id] = parent
    for vehicle_id in parents:  # every chain of parents reaches the leader: a tree
        seen = {vehicle_id}
        node = vehicle_id
        while node != leader_id:
            node = parents[node]
            if node in seen:
                raise fail("vehicles", f"the parents form a cycle through vehicle {vehicle_id}")
            seen.add(node)
    return ConsensusSpec(
        leader_id=leader_id,
        virtual=virtual,
        s1_m_s2=s1,
        s2_m_s2=s2,
        leader_max_acceleration_m_s2=a_max,
        boundary_position_m=number("boundary_position_m", 3.0, 0.0, 20.0),
        boundary_velocity_m_s=number("boundary_velocity_m_s", 4.0, 0.0, 20.0),
        stale_after_s=number("stale_after_s", 0.5, 0.05, 10.0),
        parents=parents,
        offsets_ned_m=offsets,
    )
