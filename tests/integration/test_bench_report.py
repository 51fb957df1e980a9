"""``loadlift bench report`` as a user runs it: each benchmark a real process of its own, one
dated results page, the JSON naming it."""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation.bench_report import machine

ROOT = Path(__file__).resolve().parents[2]


def report(*options: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "groundstation", "bench", "report", *options],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def tables(page: str) -> dict[str, dict[str, list[str]]]:
    """Each section's table, as measure -> [value, target, result]."""
    found: dict[str, dict[str, list[str]]] = {}
    for section in page.split("\n## ")[1:]:
        heading, _, body = section.partition("\n")
        rows = [line.strip("|").split("|") for line in body.splitlines() if line.startswith("|")]
        found[heading] = {cells[0].strip(): [c.strip() for c in cells[1:]] for cells in rows[2:]}
    return found


# Untimed: it checks the page against the JSON, not the numbers against their targets.
@pytest.mark.integration
@pytest.mark.untimed
def test_a_quick_report_writes_todays_page_with_each_benchmarks_numbers(tmp_path: Path) -> None:
    out = tmp_path / "results"
    result = report("--quick", "--only", "plant,link", "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr

    summary = json.loads(result.stdout.strip().splitlines()[-1])
    page_path = out / f"{datetime.date.today().isoformat()}-report.md"
    assert summary["page"] == str(page_path)
    assert page_path.is_file()
    assert set(summary["benchmarks"]) == {"plant", "link"}
    assert summary["failed"] == []
    # Progress: which benchmark runs, then what it gave.
    assert "[1/2] plant: loadlift bench plant --steps 20000 --batch 32 --json" in result.stderr
    assert "[2/2] link: " in result.stderr and "targets met" in result.stderr

    page = page_path.read_text()
    today = datetime.date.today().isoformat()
    assert page.startswith("# Benchmark report\n")
    assert f"Measured {today} on {machine()}." in page
    assert f"`loadlift bench report --quick --only plant,link --out {out}`" in page
    sections = tables(page)
    assert {"Summary", "plant", "link"} <= set(sections)
    for name in ("plant", "link"):
        counted = summary["benchmarks"][name]
        met = f"{counted['targets_met']} of {counted['targets']}"
        assert sections["Summary"][f"[{name}](#{name})"][0] == met

    plant = summary["benchmarks"]["plant"]["result"]
    plant_rows = sections["plant"]
    assert "`loadlift bench plant --steps 20000 --batch 32 --json`" in page
    value, target, verdict = plant_rows["plant steps/s, one vehicle"]
    assert value == str(plant["plant_steps_per_s"]) and target == ">= 60000"
    assert verdict == ("pass" if plant["plant_steps_per_s"] >= 60_000 else "miss")
    assert plant_rows["rollouts in the batch"][0] == "32"

    link = summary["benchmarks"]["link"]["result"]
    link_rows = sections["link"]
    assert link["vehicles"] == 1 and link["telemetry_samples"] > 0
    value, target, verdict = link_rows["setpoint period p99 (ms)"]
    assert float(value) == pytest.approx(link["setpoint_period_ms_p99"], rel=1e-3)
    assert target == "<= 25"
    assert verdict == ("pass" if link["setpoint_period_ms_p99"] <= 25.0 else "miss")
    passed = sum(row[2] == "pass" for row in link_rows.values())
    assert passed == summary["benchmarks"]["link"]["targets_met"]
    assert summary["benchmarks"]["link"]["targets"] == 5


def test_report_errors_are_one_line_saying_what_to_do(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    unwritable = report("--quick", "--out", str(blocker / "results"), timeout_s=60)
    assert unwritable.returncode == 2
    assert unwritable.stderr.count("\n") == 1, unwritable.stderr
    assert "cannot write the results page into" in unwritable.stderr
    assert "pass --out DIR with a folder you can write" in unwritable.stderr

    nothing = report("--no-px4", "--only", "hil,autopilots", "--out", str(tmp_path), timeout_s=60)
    assert nothing.returncode == 2
    assert "nothing to run: hil (needs real PX4: --no-px4)" in nothing.stderr

    missing = report("--px4-dir", str(tmp_path / "no-px4"), "--out", str(tmp_path), timeout_s=60)
    assert missing.returncode == 2
    assert "does not exist (expected a PX4 SITL build" in missing.stderr
    assert not list(tmp_path.glob("*-report.md"))
