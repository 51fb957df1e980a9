"""``loadlift sitl --fault``: bad SPECs fail before any process starts, naming the field."""

from __future__ import annotations

import pytest

from groundstation.launcher import SitlConfig, run_sitl

pytestmark = pytest.mark.untimed


@pytest.mark.parametrize(
    ("spec", "names"),
    [
        ("link:vehicle=3,loss=20", "vehicle 3 is not in the mission"),
        ("link:vehicle=1,loss=200", "loss must be in [0, 100]"),
        ("kill:plane", "kill takes groundstation or plant or vehicle=N"),
        ("restart:groundstation", "restart takes plant or vehicle=N"),
        ("restart:plant,vehicle=1", "restart:plant takes no other keys"),
        ("motor:vehicle=1", "motor needs index="),
        ("gust:vehicle=1,north_n=1@5", "@t=SECONDS"),
    ],
)
def test_bad_fault_spec_exits_2_naming_the_field(
    spec: str, names: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run_sitl(SitlConfig(faults=(spec,))) == 2
    assert names in capsys.readouterr().err
