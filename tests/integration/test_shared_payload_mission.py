"""``loadlift sitl --mission consensus-payload``: four vehicle processes carry one payload
through the whole stack, each following a virtual leader in consensus. Two full missions (the
plan and its cubic baseline, about 3 minutes): marked slow, outside the default suite; run with
``pytest -m slow``. The bounds are looser than the issue's targets (docs/consensus.md gives the
measured numbers): the test guards the mechanism (a still start, the ring kept apart, the
plan far better than the cubic flown the same way), not a busy machine's timing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def fly(mission: str, logs: Path) -> dict[str, Any]:
    result = subprocess.run(
        [sys.executable, "-m", "groundstation", "sitl", "--mission", mission, "--json"]
        + ["--logs", str(logs)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=420,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    summary: dict[str, Any] = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] is True, summary
    return summary


@pytest.mark.timeout(900)
def test_the_planned_move_stills_the_shared_payload_against_the_cubic(tmp_path: Path) -> None:
    planned = fly("consensus-payload", tmp_path / "planned")
    cubic = fly("consensus-payload-cubic", tmp_path / "cubic")
    for summary in (planned, cubic):
        assert "warnings" not in summary, summary  # the move started with the payload still
        assert summary["payload_swing_before_start_deg"] < 0.02
        assert summary["min_separation_m"] >= 1.0
    assert cubic["payload_residual_swing_deg"] > 1.0
    ratio = planned["payload_residual_swing_deg"] / cubic["payload_residual_swing_deg"]
    assert ratio < 0.08, (planned, cubic)  # measured 0.028-0.029
    assert planned["sync_error_max_after_3s_m"] < 0.06  # measured 0.041-0.042
    assert planned["leader"] == "virtual"
