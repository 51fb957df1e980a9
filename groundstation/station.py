"""The ground-station process: ``python -m groundstation run MISSION``.

Opens the Zenoh link, the Rerun sink (live view and/or recording), flies the mission with the
fleet manager while the terminal shows phase, vehicles and time, and prints the summary; with
``json_output`` the last stdout line is one JSON object.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.text import Text

from groundstation.link import FleetLink, GroundZenohSettings
from groundstation.mission import Mission
from groundstation.runner import Progress, run_mission
from vehicle.interface import Keys, Trajectory


@dataclass(frozen=True)
class StationConfig:
    mission: Mission
    zenoh: GroundZenohSettings = field(default_factory=GroundZenohSettings)
    keys: Keys = field(default_factory=Keys)
    record_path: Path | None = None
    viewer: str = "none"  # spawn | serve | none
    json_output: bool = False
    discovery_timeout_s: float = 90.0


def main(config: StationConfig) -> dict[str, Any]:
    """Fly the mission; returns (and prints) the summary."""
    console = Console(stderr=True)
    sink = _open_sink(config, console)

    def interrupted(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupted)
    mission = config.mission
    try:
        on_telemetry = sink.log_telemetry if sink is not None else None
        with FleetLink(config.keys, config.zenoh, on_telemetry=on_telemetry) as link:
            if sink is not None and mission.obstacles:
                sink.log_obstacles([(o.min_ned_m, o.max_ned_m) for o in mission.obstacles])

            def on_plan(vehicle_id: int, trajectory: Trajectory) -> None:
                if sink is not None:
                    import numpy as np

                    times = np.linspace(0.0, trajectory.duration_s, 200)
                    points = np.array([trajectory.sample(t).position_ned_m for t in times])
                    sink.log_plan(vehicle_id, points)

            progress = Progress()
            live = Live(
                Text(progress.line()), console=console, refresh_per_second=5, transient=False
            )
            refresher_stop = threading.Event()

            def refresh() -> None:
                while not refresher_stop.wait(0.2):
                    live.update(Text(progress.line()))

            with live:
                thread = threading.Thread(target=refresh, daemon=True)
                thread.start()
                try:
                    if mission.consensus is not None:
                        from groundstation.consensus.runner import run_consensus_mission

                        summary = run_consensus_mission(
                            mission,
                            link,
                            progress,
                            on_plan=on_plan,
                            on_sync=sink.log_sync_error if sink is not None else None,
                            discovery_timeout_s=config.discovery_timeout_s,
                        )
                    else:
                        summary = run_mission(
                            mission,
                            link,
                            progress,
                            on_plan=on_plan,
                            discovery_timeout_s=config.discovery_timeout_s,
                        )
                except KeyboardInterrupt:
                    summary = {"ok": False, "mission": mission.name, "error": "interrupted"}
                finally:
                    refresher_stop.set()
                    thread.join(timeout=1.0)
                    live.update(Text(progress.line()))
    finally:
        signal.signal(signal.SIGTERM, previous)
        console.line()  # end the progress line before the summary
        if sink is not None:
            sink.close()
    if config.record_path is not None:
        summary["recording"] = str(config.record_path)
    if sink is not None and getattr(sink, "url", None):
        summary["viewer_url"] = sink.url
    _print_summary(summary, config.json_output, console)
    return summary


def _open_sink(config: StationConfig, console: Console) -> Any:
    if config.record_path is None and config.viewer == "none":
        return None
    from groundstation.viz.rerun_sink import RerunSink, ViewerMode

    if config.record_path is not None:
        config.record_path.parent.mkdir(parents=True, exist_ok=True)
    plant = config.mission.plant
    on_cable = plant.load in ("slung", "shared")  # a load that swings: angles to plot
    sink = RerunSink(
        recording_path=config.record_path,
        viewer=ViewerMode(config.viewer),
        vehicle_ids=[v.id for v in config.mission.vehicles],
        cable_length_m=plant.cable_length_m if on_cable else None,
        suspended_load=on_cable,
        consensus=config.mission.consensus is not None,
    )
    if getattr(sink, "url", None):
        console.print(f"Rerun web viewer: {sink.url}")
    return sink


def _print_summary(summary: dict[str, Any], json_output: bool, console: Console) -> None:
    if not json_output:
        state = "[green]ok[/green]" if summary.get("ok") else "[red]failed[/red]"
        console.print(f"mission {summary.get('mission')}: {state}")
        # soft_wrap: a summary line stays one line however wide the terminal (or a pipe) is.
        for key in ("error", "land_error"):
            if key in summary:
                console.print(f"  {key.replace('_', ' ')}: {summary[key]}", soft_wrap=True)
        for warning in summary.get("warnings", []):
            console.print(f"  warning: {warning}", soft_wrap=True)
        for vehicle in summary.get("vehicles", []):
            console.print("  " + "  ".join(f"{k}={v}" for k, v in vehicle.items()), soft_wrap=True)
        if "recording" in summary:
            console.print(
                f"  recording: {summary['recording']} (open with: rerun {summary['recording']})"
            )
    sys.stdout.write(json.dumps(summary) + "\n" if json_output else "")
    sys.stdout.flush()
