"""A small run of the vehicle-side fuzzing (the bench runs it at scale): decoders, the
trajectory validator and the setpoint path, with hostile input from hypothesis."""

from __future__ import annotations

from vehicle.fuzz import DECODERS, Fuzzer


def test_decoders_validator_and_setpoint_path_survive_hostile_input() -> None:
    counts = Fuzzer(derandomize=True).run(1500)
    assert counts.crashes == 0, "\n".join(counts.crash_examples)
    assert counts.nonfinite_setpoints_sent == 0
    assert counts.cases >= 1400
    for name in DECODERS:
        assert counts.per_target[f"decode.{name}"] > 50
    assert counts.per_target["trajectory"] > 100 and counts.per_target["setpoint"] > 100
    # Meaningful input: some of it is accepted (and its setpoints checked), most rejected.
    assert counts.accepted > 10 and counts.rejected > counts.accepted
    # and flown through: every planner-like move passes (the hostile shapes pass rarely, 7-23
    # of 300 in the derandomized run, varying with what else the process has imported).
    gentle = counts.per_target["trajectory.gentle"]
    assert gentle == 30 and counts.per_target["trajectory.gentle_accepted"] == gentle
    accepted = counts.per_target["trajectory.accepted"]
    assert counts.setpoints_checked >= 25 * accepted  # 25 samples of each accepted one
