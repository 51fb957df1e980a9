"""Contract tests of the consensus command: round trip, and rejection of malformed or
out-of-range plans with a MessageError naming the field (before anything reaches a vehicle)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from vehicle.interface import (
    MAGIC,
    SCHEMA_VERSION,
    Command,
    CommandKind,
    ConsensusNeighbour,
    ConsensusPlan,
    MessageError,
    MessageType,
    SampledTrajectory,
    Status,
    VehicleMode,
)

pytestmark = pytest.mark.untimed


def _trajectory() -> SampledTrajectory:
    t = np.linspace(0.0, 3.0, 31)
    position = np.column_stack([0.5 * t, np.zeros_like(t), np.full_like(t, -1.5)])
    return SampledTrajectory("leader", t, position)


def _plan(**overrides: Any) -> ConsensusPlan:
    values: dict[str, Any] = dict(
        consensus_id="formation",
        vehicle_id=3,
        offset_ned_m=(0.0, 4.0, 0.0),
        leader_id=1,
        leader_weight=0.5,
        neighbours=(ConsensusNeighbour(2, 1.0, (0.0, 2.0, 0.0)),),
        s1_m_s2=2.4,
        s2_m_s2=1.2,
        leader_max_acceleration_m_s2=1.0,
        boundary_position_m=0.5,
        boundary_velocity_m_s=1.0,
        leader_trajectory=_trajectory(),
        start_unix_s=1.7e9,
        stale_after_s=0.4,
    )
    values.update(overrides)
    return ConsensusPlan(**values)


def _body() -> dict[str, Any]:
    return json.loads(Command(CommandKind.START_CONSENSUS, consensus=_plan()).encode()[4:])


def _raw(body: dict[str, Any]) -> bytes:
    return MAGIC + bytes((SCHEMA_VERSION, int(MessageType.COMMAND))) + json.dumps(body).encode()


def test_round_trip_keeps_every_field() -> None:
    plan = _plan()
    decoded = Command.decode(Command(CommandKind.START_CONSENSUS, consensus=plan).encode())
    assert decoded.kind == CommandKind.START_CONSENSUS
    got = decoded.consensus
    assert got is not None
    for name in (
        "consensus_id",
        "vehicle_id",
        "offset_ned_m",
        "leader_id",
        "leader_weight",
        "neighbours",
        "s1_m_s2",
        "s2_m_s2",
        "leader_max_acceleration_m_s2",
        "boundary_position_m",
        "boundary_velocity_m_s",
        "start_unix_s",
        "stale_after_s",
    ):
        assert getattr(got, name) == getattr(plan, name), name
    assert_allclose(got.leader_trajectory.sample(1.7).position_ned_m, [0.85, 0.0, -1.5])


def test_status_reports_the_consensus_state() -> None:
    status = Status(3, VehicleMode.HOVER, "r", "", "", (), consensus="holding: neighbour 2 stale")
    assert Status.decode(status.encode()).consensus == "holding: neighbour 2 stale"


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda b: b["consensus"].update(s1_m_s2=2.1), "consensus.s1_m_s2"),  # <= s2 + a_max
        (lambda b: b["consensus"].update(s2_m_s2=1.0), "consensus.s2_m_s2"),  # <= a_max
        (lambda b: b["consensus"].update(s1_m_s2=80.0), "consensus.s1_m_s2"),  # > 50
        (lambda b: b["consensus"].update(s1_m_s2="2.4"), "consensus.s1_m_s2"),
        (
            lambda b: b["consensus"].update(boundary_position_m=-0.1),
            "consensus.boundary_position_m",
        ),
        (lambda b: b["consensus"].update(leader_weight=-1), "consensus.leader_weight"),
        (lambda b: b["consensus"].update(vehicle_id=0), "consensus.vehicle_id"),
        (lambda b: b["consensus"].update(leader_id=3), "consensus.leader_id"),  # itself
        (lambda b: b["consensus"].update(leader_id=2), "consensus.neighbours"),  # listed twice
        (lambda b: b["consensus"].update(leader_id=True), "consensus.leader_id"),
        (lambda b: b["consensus"].update(offset_ned_m=[0, 1]), "consensus.offset_ned_m"),
        (lambda b: b["consensus"].update(offset_ned_m=[0, 500, 0]), "consensus.offset_ned_m[1]"),
        (lambda b: b["consensus"].update(stale_after_s=0.0), "consensus.stale_after_s"),
        (lambda b: b["consensus"].update(start_unix_s=-5), "consensus.start_unix_s"),
        (lambda b: b["consensus"].update(extra=1), "consensus.extra"),
        (lambda b: b["consensus"].pop("leader_trajectory"), "consensus.leader_trajectory"),
        (lambda b: b["consensus"].pop("s2_m_s2"), "consensus.s2_m_s2"),
        (lambda b: b.pop("consensus"), "command.consensus"),
        (
            lambda b: b["consensus"]["neighbours"][0].update(weight=5000.0),
            "consensus.neighbours[0].weight",
        ),
        (
            lambda b: b["consensus"]["neighbours"].append(dict(b["consensus"]["neighbours"][0])),
            "consensus.neighbours",
        ),  # the same neighbour twice
        (
            lambda b: b["consensus"]["neighbours"][0].update(vehicle_id=3),
            "consensus.neighbours",
        ),  # itself
        (
            lambda b: b["consensus"].update(
                leader_weight=0.0,
                neighbours=[{"vehicle_id": 2, "weight": 0, "offset_ned_m": [0, 0, 0]}],
            ),
            "consensus.leader_weight",
        ),  # no positive edge
        (
            lambda b: b["consensus"]["leader_trajectory"].update(t_s=[0.0, 0.0] + [1.0] * 29),
            "trajectory.t_s[1]",
        ),
        (lambda b: b["consensus"].update(neighbours={"2": 1}), "consensus.neighbours"),
    ],
)
def test_rejects_bad_plans_naming_the_field(edit: Any, field: str) -> None:
    body = _body()
    edit(body)
    with pytest.raises(MessageError) as caught:
        Command.decode(_raw(body))
    assert caught.value.field == field, str(caught.value)


def test_rejects_nan_in_the_json_body() -> None:
    payload = _raw(_body()).replace(b'"s1_m_s2": 2.4', b'"s1_m_s2": NaN')
    with pytest.raises(MessageError, match="non-finite"):
        Command.decode(payload)


def test_constructor_checks_too() -> None:
    with pytest.raises(MessageError, match=r"consensus\.s1_m_s2"):
        _plan(s1_m_s2=1.0)
    with pytest.raises(MessageError, match=r"command\.consensus"):
        Command(CommandKind.START_CONSENSUS)
