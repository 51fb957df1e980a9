"""The Rerun sink: what is logged is what the recording holds, read back with Rerun's own reader
(``rerun.chunk.RrdReader``, through ``read_recording``); the live viewers start and stop cleanly."""

from __future__ import annotations

import json
import logging
import math
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundstation.link import TelemetryRecord
from groundstation.viz.rerun_sink import (
    WORLD_FRAME,
    RecordingContents,
    RerunSink,
    ViewerMode,
    read_recording,
    verify_recording,
)
from tests.helpers import free_tcp_port, processes_with, tcp_accepts, wait_until
from vehicle.interface import Telemetry, VehicleMode

T0_UNIX_S = 1_750_000_000.0
RATE_HZ = 100.0
SAMPLES = 200
CABLE_M = 0.6
NAN3 = (math.nan, math.nan, math.nan)
OBSTACLES = [((1.0, -0.5, -2.0), (1.4, 0.5, 0.0)), ((3.0, 2.0, -1.0), (3.5, 2.6, 0.0))]


def attitude(vehicle_id: int, t_s: float) -> Rotation:
    """A moving, tilted attitude (body FRD -> NED), so body and world frames differ."""
    return Rotation.from_euler(
        "ZYX", [0.4 * t_s + vehicle_id, 0.15 * math.cos(2 * t_s), 0.1 * math.sin(3 * t_s)]
    )


def sample(vehicle_id: int, i: int) -> TelemetryRecord:
    """Vehicle flying north with a swinging load; a load dropout at 50..59, no setpoint every
    40th sample."""
    t_s = i / RATE_HZ
    position = np.array([t_s, 1.5 * vehicle_id, -1.5 + 0.1 * math.sin(t_s)])
    phi, theta = 0.3 * math.sin(2 * math.pi * 0.6 * t_s), 0.2 * math.cos(2 * math.pi * 0.6 * t_s)
    offset_body = CABLE_M * np.array(
        [math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(theta) * math.cos(phi)]
    )
    rotation = attitude(vehicle_id, t_s)
    x, y, z, w = rotation.as_quat()
    load_valid = not 50 <= i < 60
    load = tuple(position + rotation.apply(offset_body)) if load_valid else NAN3
    reference = tuple(position + [0.05, -0.02, 0.01]) if i % 40 else NAN3
    telemetry = Telemetry(
        vehicle_id=vehicle_id,
        seq=i,
        t_s=t_s,
        sample_unix_s=T0_UNIX_S + t_s,
        position_ned_m=tuple(position),
        velocity_ned_m_s=(1.0, 0.0, 0.0),
        quaternion_wxyz=(w, x, y, z),
        rates_frd_rad_s=(0.0, 0.0, 0.0),
        load_angles_rad=(phi, theta) if load_valid else (math.nan, math.nan),
        load_rates_rad_s=(0.0, 0.0),
        load_position_ned_m=load,
        reference_position_ned_m=reference,
        armed=True,
        mode=VehicleMode.TRACKING,
        flight_mode=0,
        load_valid=load_valid,
        autopilot_connected=True,
        battery_remaining=0.9,
        battery_voltage_v=11.8,
    )
    return TelemetryRecord(telemetry, T0_UNIX_S + t_s + 0.003 + 0.001 * (i % 5))


def plan(vehicle_id: int) -> np.ndarray:
    north = np.linspace(0.0, 2.0, 21)
    return np.stack([north, np.full(21, 1.5 * vehicle_id), np.full(21, -1.5)], axis=1)


def to_ns(unix_s: float) -> int:
    return round(unix_s * 1e9)


def rows(contents: RecordingContents, entity: str, component: str) -> list:
    return contents.components[(entity, component)].rows


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[RecordingContents, dict]:
    path = tmp_path_factory.mktemp("viz") / "flight.rrd"
    records = {vid: [sample(vid, i) for i in range(SAMPLES)] for vid in (1, 2)}
    sink = RerunSink(
        recording_path=path, viewer=ViewerMode.NONE, vehicle_ids=[1, 2], cable_length_m=CABLE_M
    )
    sink.log_obstacles(OBSTACLES)
    for vid in (1, 2):
        sink.log_plan(vid, plan(vid))
    started = time.perf_counter()
    for i in range(SAMPLES):
        for vid in (1, 2):
            sink.log_telemetry(records[vid][i])
    caller_s = time.perf_counter() - started
    started = time.perf_counter()
    sink.close()
    close_s = time.perf_counter() - started
    stats = sink.stats
    print(
        f"\n[viz] {2 * SAMPLES} records: log_telemetry {caller_s / (2 * SAMPLES) * 1e6:.1f} us"
        f"/record (caller), Rerun sends {stats['send_s'] / (2 * SAMPLES) * 1e6:.1f} us/record"
        f" (sink thread, {stats['batches']} batches), close {close_s * 1e3:.0f} ms"
    )
    assert stats["records"] == 2 * SAMPLES and stats["rejected"] == stats["send_errors"] == 0
    verify_recording(path)  # every chunk decodes as its Rerun type; the footer is there
    return read_recording(path), records


def test_scene_and_plot_entities_exist(recorded: tuple[RecordingContents, dict]) -> None:
    contents, _ = recorded
    paths = contents.entity_paths()
    assert contents.application_id == "loadlift"
    for vid in (1, 2):
        for suffix in ("", "/load", "/cable", "/plan", "/flown", "/body"):
            assert f"/world/vehicle{vid}{suffix}" in paths, sorted(paths)
        for plot in (
            "load_angle/phi_deg",
            "load_angle/theta_deg",
            "tracking_error_m",
            "position/north_m",
            "position/east_m",
            "position/down_m",
            "setpoint/north_m",
            "setpoint/east_m",
            "setpoint/down_m",
            "latency_ms",
        ):
            assert (f"/plots/vehicle{vid}/{plot}", "Scalars:scalars") in contents.components
    assert "/world/obstacles" in paths
    assert rows(contents, "/world", "ViewCoordinates:xyz") == [[[5, 3, 2]]]  # forward-right-down


def test_blueprint_declares_the_world_and_the_plots(
    recorded: tuple[RecordingContents, dict],
) -> None:
    contents, _ = recorded
    views = {view.name: view for view in contents.views}
    world = views["World (NED)"]
    assert world.kind == "3D" and world.origin == "/world"
    expected = {
        "Load angles [deg]": "load_angle/**",
        "Tracking error [m]": "tracking_error_m",
        "north: setpoint vs state [m]": "setpoint/north_m",
        "east: setpoint vs state [m]": "position/east_m",
        "down: setpoint vs state [m]": "setpoint/down_m",
        "Link latency [ms]": "latency_ms",
    }
    for name, suffix in expected.items():
        assert views[name].kind == "TimeSeries"
        for vid in (1, 2):
            assert f"+ /plots/vehicle{vid}/{suffix}" in views[name].contents
    # Panels only for what the mission has: this one has no followers.
    assert not [name for name in views if name.startswith("Consensus")], sorted(views)


def test_the_3d_view_frames_the_mission_from_outside(
    recorded: tuple[RecordingContents, dict],
) -> None:
    """The last blueprint's camera (it follows the volume as obstacles, first positions and
    plans arrive) sits outside the mission's volume, above it, looks at its centre and has all
    of it well inside Rerun's field of view (about 55 deg vertically), filling a good part."""
    contents, records = recorded
    points = [np.array(box) for box in OBSTACLES]
    points += [plan(vid) for vid in (1, 2)]
    points += [np.array([records[vid][0].telemetry.position_ned_m]) for vid in (1, 2)]
    every = np.concatenate([p.reshape(-1, 3) for p in points])
    low, high = every.min(axis=0), every.max(axis=0)
    world = [view for view in contents.views if view.name == "World (NED)"][-1]
    assert world.eye_position is not None and world.eye_look_target is not None
    eye, target = np.array(world.eye_position), np.array(world.eye_look_target)
    assert np.allclose(target, (low + high) / 2.0, atol=1e-5)
    assert np.any((eye < low) | (eye > high)) and eye[2] < low[2] - 1.0  # outside, above
    corners = np.array(
        [[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])]
    )
    axis = (target - eye) / np.linalg.norm(target - eye)
    to_corners = (corners - eye) / np.linalg.norm(corners - eye, axis=1, keepdims=True)
    off_axis_deg = np.degrees(np.arccos(np.clip(to_corners @ axis, -1.0, 1.0)))
    assert off_axis_deg.max() < 25.0, off_axis_deg  # inside half of 55 deg, with room
    assert off_axis_deg.max() > 12.0, off_axis_deg  # not a speck in the distance


def test_panels_only_for_what_the_mission_has(tmp_path: Path) -> None:
    """A mission without a load on a cable gets no load-angle panel (the ground station's sink,
    as it opens it for such a mission)."""
    from dataclasses import replace

    from rich.console import Console

    from groundstation.mission import load_mission
    from groundstation.station import StationConfig, _open_sink

    mission = load_mission("default")
    for load, panel in (("fixed", False), ("none", False), ("slung", True)):
        path = tmp_path / f"{load}.rrd"
        config = StationConfig(
            mission=replace(mission, plant=replace(mission.plant, load=load)), record_path=path
        )
        sink = _open_sink(config, Console(stderr=True))
        sink.close()
        views = {view.name for view in read_recording(path).views}
        assert "Tracking error [m]" in views and ("Load angles [deg]" in views) == panel, views


def test_sample_time_timeline_spans_the_logged_times(
    recorded: tuple[RecordingContents, dict],
) -> None:
    contents, records = recorded
    for vid in (1, 2):
        expected = np.array([to_ns(r.telemetry.sample_unix_s) for r in records[vid]])
        for entity, component in (
            (f"/world/vehicle{vid}", "Transform3D:translation"),
            (f"/world/vehicle{vid}/load", "Points3D:positions"),
            (f"/plots/vehicle{vid}/latency_ms", "Scalars:scalars"),
        ):
            times = contents.components[(entity, component)].times_ns
            assert times is not None and len(times) == SAMPLES
            assert np.abs(times - expected).max() <= 1_000  # 1 us: float seconds -> ns
        times = contents.components[(f"/world/vehicle{vid}", "Transform3D:translation")].times_ns
        assert times is not None
        assert times[0] == pytest.approx(to_ns(T0_UNIX_S), abs=1_000)
        assert times[-1] == pytest.approx(to_ns(T0_UNIX_S + (SAMPLES - 1) / RATE_HZ), abs=1_000)


def test_load_lands_on_the_logged_world_position(recorded: tuple[RecordingContents, dict]) -> None:
    """The load is logged under the vehicle transform in the body frame; applying the recorded
    transform must give back the world position that was logged, and the cable must end there."""
    contents, records = recorded
    for vid in (1, 2):
        translations = rows(contents, f"/world/vehicle{vid}", "Transform3D:translation")
        quaternions = rows(contents, f"/world/vehicle{vid}", "Transform3D:quaternion")
        loads = rows(contents, f"/world/vehicle{vid}/load", "Points3D:positions")
        cables = rows(contents, f"/world/vehicle{vid}/cable", "LineStrips3D:strips")
        checked = 0
        for record, (t,), (q,), load, cable in zip(
            records[vid], translations, quaternions, loads, cables, strict=True
        ):
            telemetry = record.telemetry
            assert np.allclose(t, telemetry.position_ned_m, atol=1e-6)
            if not telemetry.load_valid:
                assert load == [] and cable == []  # a gap, not a stale load
                continue
            world = np.asarray(t) + Rotation.from_quat(q).apply(load[0])
            assert np.abs(world - telemetry.load_position_ned_m).max() < 1e-6
            assert np.allclose(cable[0][0], 0.0) and np.allclose(cable[0][1], load[0])
            checked += 1
        assert checked == SAMPLES - 10


def test_plots_hold_angles_errors_setpoints_and_latency(
    recorded: tuple[RecordingContents, dict],
) -> None:
    contents, records = recorded
    for vid in (1, 2):
        plots = f"/plots/vehicle{vid}"

        def series(name: str, plots: str = plots) -> list:
            return rows(contents, f"{plots}/{name}", "Scalars:scalars")

        for i, record in enumerate(records[vid]):
            telemetry = record.telemetry
            position = np.array(telemetry.position_ned_m)
            reference = np.array(telemetry.reference_position_ned_m)
            if telemetry.load_valid:
                phi, theta = telemetry.load_angles_rad
                assert series("load_angle/phi_deg")[i] == pytest.approx([math.degrees(phi)])
                assert series("load_angle/theta_deg")[i] == pytest.approx([math.degrees(theta)])
            else:
                assert series("load_angle/phi_deg")[i] == []
            if np.isfinite(reference).all():
                error = float(np.linalg.norm(position - reference))
                assert series("tracking_error_m")[i] == pytest.approx([error], abs=1e-9)
                assert series("setpoint/east_m")[i] == pytest.approx([reference[1]])
            else:
                assert series("tracking_error_m")[i] == [] and series("setpoint/down_m")[i] == []
            for axis, value in zip(("north", "east", "down"), position, strict=True):
                assert series(f"position/{axis}_m")[i] == pytest.approx([value])
            latency_ms = (record.arrival_unix_s - telemetry.sample_unix_s) * 1e3
            assert series("latency_ms")[i] == pytest.approx([latency_ms], abs=1e-6)


def test_plan_flown_path_and_obstacles_are_in_world_coordinates(
    recorded: tuple[RecordingContents, dict],
) -> None:
    contents, records = recorded
    for vid in (1, 2):
        base = f"/world/vehicle{vid}"
        (strips,) = rows(contents, f"{base}/plan", "LineStrips3D:strips")
        assert np.allclose(strips[0], plan(vid), atol=1e-6)
        # Their frame is the world's, not the vehicle transform's they sit under.
        assert rows(contents, f"{base}/plan", "CoordinateFrame:frame") == [[WORLD_FRAME]]
        assert rows(contents, f"{base}/flown", "CoordinateFrame:frame") == [[WORLD_FRAME]]
        flown = np.array(rows(contents, f"{base}/flown", "LineStrips3D:strips")[-1][0])
        positions = np.array([r.telemetry.position_ned_m for r in records[vid]])
        assert len(flown) >= 30  # ~2 m of flight at >= 5 cm spacing
        assert np.allclose(flown[0], positions[0], atol=1e-6)
        nearest = np.abs(flown[:, None, :] - positions[None, :, :]).max(axis=2).min(axis=1)
        assert nearest.max() < 1e-6  # every flown point is a logged position
        # The load's swept path: world coordinates, every point a logged load position.
        assert rows(contents, f"{base}/load_path", "CoordinateFrame:frame") == [[WORLD_FRAME]]
        swept = np.array(rows(contents, f"{base}/load_path", "LineStrips3D:strips")[-1][0])
        loads = np.array([r.telemetry.load_position_ned_m for r in records[vid]])
        loads = loads[np.isfinite(loads).all(axis=1)]
        assert len(swept) >= 30
        nearest = np.abs(swept[:, None, :] - loads[None, :, :]).max(axis=2).min(axis=1)
        assert nearest.max() < 1e-5
    (centers,) = rows(contents, "/world/obstacles", "Boxes3D:centers")
    (half_sizes,) = rows(contents, "/world/obstacles", "Boxes3D:half_sizes")
    for box, center, half in zip(OBSTACLES, centers, half_sizes, strict=True):
        lo, hi = np.array(box[0]), np.array(box[1])
        assert np.allclose(center, (lo + hi) / 2, atol=1e-6)
        assert np.allclose(half, (hi - lo) / 2, atol=1e-6)


def test_bad_input_is_rejected_and_unknown_vehicles_are_added(tmp_path: Path) -> None:
    path = tmp_path / "bad.rrd"
    good = sample(1, 0)
    t = good.telemetry
    with RerunSink(recording_path=path, viewer=ViewerMode.NONE, vehicle_ids=[1]) as sink:
        sink.log_telemetry(TelemetryRecord(_replace(t, position_ned_m=NAN3), 0.0))
        sink.log_telemetry(TelemetryRecord(_replace(t, quaternion_wxyz=(0.0, 0.0, 0.0, 0.0)), 0.0))
        sink.log_telemetry(TelemetryRecord(_replace(t, sample_unix_s=math.inf), 0.0))
        sink.log_telemetry(good)
        sink.log_telemetry(sample(3, 0))  # not declared up front
        with pytest.raises(ValueError, match="positions_ned_m"):
            sink.log_plan(1, np.array([[0.0, 0.0, math.nan], [1.0, 0.0, 0.0]]))
        with pytest.raises(ValueError, match=r"boxes\[0\]"):
            sink.log_obstacles([((1.0, 1.0, 1.0), (0.0, 2.0, 2.0))])
        stats = sink.stats
    assert stats["rejected"] == 3 and stats["records"] == 2
    sink.close()  # idempotent
    sink.log_telemetry(good)  # ignored after close
    contents = read_recording(path)
    assert len(contents.components[("/world/vehicle1", "Transform3D:translation")].rows) == 1
    assert ("/world/vehicle3/load", "Points3D:positions") in contents.components
    assert ("/plots/vehicle3/latency_ms", "SeriesLines:names") in contents.components


def test_per_record_cost_four_vehicles_at_100_hz(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Not a timed test: prints what 4 vehicles x 100 Hz cost, paced in real time for 2 s, with
    the web viewer served and a file recorded (the sink's two channels: 0.1 s and 1 s batches),
    and with a file only."""
    duration_s, vehicles = 2.0, (1, 2, 3, 4)
    records = [sample(vid, i) for i in range(int(duration_s * RATE_HZ)) for vid in vehicles]
    lines = []
    for viewer in (ViewerMode.SERVE, ViewerMode.NONE):
        path = tmp_path / f"cost_{viewer.value}.rrd"
        sink = RerunSink(
            recording_path=path,
            viewer=viewer,
            vehicle_ids=vehicles,
            web_port=free_tcp_port() if viewer is ViewerMode.SERVE else None,
        )
        caller_s = 0.0
        started = time.monotonic()
        for i in range(0, len(records), len(vehicles)):
            time.sleep(max(0.0, started + i / len(vehicles) / RATE_HZ - time.monotonic()))
            begin = time.perf_counter()
            for record in records[i : i + len(vehicles)]:
                sink.log_telemetry(record)
            caller_s += time.perf_counter() - begin
        sink.close()
        stats = sink.stats
        assert stats["records"] == len(records) and stats["send_errors"] == 0
        lines.append(
            f"[viz] {viewer.value:5} + file, 4 x 100 Hz: log_telemetry"
            f" {caller_s / len(records) * 1e6:.1f} us/record (caller); sink thread"
            f" {stats['send_s'] / len(records) * 1e6:.0f} us/record"
            f" = {stats['send_s'] / duration_s * 100:.1f}% of a core;"
            f" file {path.stat().st_size / duration_s / 1e3:.0f} kB/s of flight"
        )
    with capsys.disabled():
        print("\n" + "\n".join(lines))


def test_serve_gives_a_url_and_closes_cleanly(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    web_port, grpc_port = free_tcp_port(), free_tcp_port()
    path = tmp_path / "served.rrd"
    with caplog.at_level(logging.WARNING, logger="groundstation.viz.rerun_sink"):
        sink = RerunSink(
            recording_path=path,
            viewer=ViewerMode.SERVE,
            vehicle_ids=[1],
            web_port=web_port,
            grpc_port=grpc_port,
        )
        try:
            assert sink.url == (
                f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}"
                "%2Frelay"
            )
            with urllib.request.urlopen(sink.url, timeout=5) as page:
                assert page.status == 200 and b"<html" in page.read().lower()
            assert tcp_accepts(grpc_port)
            for i in range(20):
                sink.log_telemetry(sample(1, i))
            sink.flush()
        finally:
            sink.close()
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text
    assert wait_until(lambda: not tcp_accepts(web_port) and not tcp_accepts(grpc_port), 5.0)
    assert processes_with(f"--web-viewer-port {web_port}") == []
    verify_recording(path)  # the file still gets everything
    contents = read_recording(path)
    assert len(contents.components[("/world/vehicle1", "Transform3D:translation")].rows) == 20
    sink.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="display detection is Linux's")
def test_spawn_without_a_display_warns_once_and_keeps_recording(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    path = tmp_path / "spawned.rrd"
    with (
        caplog.at_level(logging.WARNING, logger="groundstation.viz.rerun_sink"),
        RerunSink(recording_path=path, viewer=ViewerMode.SPAWN, vehicle_ids=[1]) as sink,
    ):
        for i in range(5):
            sink.log_telemetry(sample(1, i))
        assert sink.url is None
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "not spawning" in warnings[0]
    contents = read_recording(path)
    assert len(contents.components[("/world/vehicle1", "Transform3D:translation")].rows) == 5


def _replace(telemetry: Telemetry, **changes: Any) -> Telemetry:
    from dataclasses import replace

    return replace(telemetry, **changes)


def test_analyze_psd_reads_a_vehicles_load_angles_from_a_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from groundstation.cli import main as loadlift

    path = tmp_path / "swing.rrd"
    with RerunSink(recording_path=path, viewer=ViewerMode.NONE, vehicle_ids=[1]) as sink:
        for i in range(-100, 0):  # 1 s on the ground first, the load lying beside the vehicle
            record = sample(1, i)
            on_ground = _replace(
                record.telemetry,
                position_ned_m=(0.0, 1.5, 0.0),
                load_angles_rad=(0.0, -math.pi / 2),
            )
            sink.log_telemetry(TelemetryRecord(on_ground, record.arrival_unix_s))
        for i in range(1000):  # 10 s at 100 Hz, the load dropping out for samples 50..59
            sink.log_telemetry(sample(1, i))
    assert loadlift(["analyze", "psd", str(path), "--vehicle", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["files"][0]
    # phi = 0.3 rad sin(2 pi 0.6 t): the power of a sine is amplitude^2 / 2.
    assert result["phi_total_power_deg2"] == pytest.approx(math.degrees(0.3) ** 2 / 2, rel=0.05)
    assert result["theta_total_power_deg2"] == pytest.approx(math.degrees(0.2) ** 2 / 2, rel=0.05)
    assert result["phi_peak_hz"] == pytest.approx(0.6, abs=0.1)
    assert result["samples"] == pytest.approx(1000, abs=2)
    assert result["from_s"] == pytest.approx(1.0, abs=0.02)  # from the take-off on
    assert loadlift(["analyze", "psd", str(path), "--vehicle", "3"]) == 2
    assert "no load angles for vehicle 3 (it has: vehicle1)" in capsys.readouterr().err
