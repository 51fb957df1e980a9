"""``loadlift learn lspi`` options that need no running stack: the knobs reach the learner and
bad values are refused with a clear error before anything starts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.untimed, pytest.mark.integration]  # each test a CLI process

REPO_ROOT = Path(__file__).resolve().parents[2]


def _learn(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "groundstation", "learn", "lspi", *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_knobs_reach_the_learner_and_a_fixed_h0_is_what_it_flies() -> None:
    # No exploration, no improvement: the run is h_0 alone, so greedy replay and the learning
    # run fly the same policy, and the summary names the settings it ran with.
    done = _learn(
        "--steps", "200", "--h0-feedforward", "1", "--epsilon", "0", "1", "0",
        "--k-theta", "100000", "--beta", "5", "--max-acceleration", "3", "--json",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["h0_feedforward"] == [1.0, 1.0]
    assert summary["epsilon"] == [0.0, 1.0, 0.0]
    assert summary["beta"] == 5.0 and summary["max_acceleration_m_s2"] == 3.0
    assert summary["improvements"] == 0 and summary["online"] is False
    assert 0.0 < summary["greedy_load_rms_error_m"] < 0.3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--epsilon", "1.5", "0.99", "0"], "epsilon.initial must be in [0, 1]"),
        (["--epsilon", "1", "0", "0"], "epsilon.decay must be in (0, 1]"),
        (["--beta", "-1"], "beta must be finite and > 0"),
        (["--max-acceleration", "20"], "max_acceleration_m_s2 must be in (0, 10]"),
        (["--online", "--save-trajectory", "t.json"], "drop --online"),
    ],
)
def test_bad_options_are_refused(args: list[str], message: str) -> None:
    done = _learn("--steps", "20", *args)
    assert done.returncode == 2
    assert message in done.stderr
