"""The ground station's Rerun sink: live view and ``.rrd`` recording of the fleet.

This is the only module of the project that imports ``rerun``, and the conversion from loadlift's
frames to Rerun's happens here and nowhere else.

Scene. ``world`` is NED (x north, y east, z down), declared with ``ViewCoordinates.FRD`` (a
right-handed, z-down frame), so the viewer shows -z (up) as up:

- ``world/obstacles``          Boxes3D, static.
- ``world/vehicle{id}``        Transform3D body FRD -> NED: translation = position, quaternion =
                               attitude; plus TransformAxes3D (the body axes).
- ``world/vehicle{id}/body``   Boxes3D, static: the airframe, in the body frame.
- ``world/vehicle{id}/load``   Points3D in the BODY frame, ``R^T (p_load - p)``: it inherits the
                               vehicle transform, so it lands on ``p_load`` in the world.
- ``world/vehicle{id}/cable``  LineStrips3D from the body origin (the suspension point) to the load.
- ``world/vehicle{id}/plan``   LineStrips3D, static, in world coordinates: the entity's
                               CoordinateFrame is ``tf#/world``, so the vehicle transform above it
                               does not move it. Likewise:
- ``world/vehicle{id}/flown``  LineStrips3D of the flown path (positions at least
                               ``FLOWN_MIN_STEP_M`` apart, the last ``FLOWN_MAX_POINTS``), re-logged
                               at most every ``FLOWN_PERIOD_S`` of sample time.
- ``world/vehicle{id}/load_path`` LineStrips3D of the load's swept path, in world coordinates,
                               decimated and re-logged like ``flown`` (what the obstacles must
                               clear besides the vehicle).
- ``plots/vehicle{id}/...``    Scalars: ``load_angle/{phi,theta}_deg``, ``tracking_error_m``,
                               ``position/{north,east,down}_m``, ``setpoint/{north,east,down}_m``,
                               ``latency_ms`` (arrival minus sample time), and for consensus
                               followers ``sync_error_m`` (|p_i - (p_leader + d_i)|).

Layout (the blueprint, declared in code): the 3D world on the left, its camera outside the
mission's volume (plans, obstacles, the vehicles' first positions, plus a margin) looking at all
of it; the time series on the right, for the declared vehicles, with the load-angle panel only
for a suspended load and the sync-error panel only with consensus followers; the selection
panel collapsed. When the volume grows (obstacles and first positions at the start, the plans
just before the move) the blueprint is sent again, so the camera frames it anew.

Time: every temporal row sits on the timestamp timeline ``sample_time``, the vehicle's own
``sample_unix_s``; the arrival time only enters ``latency_ms``. Missing data (no load, no
setpoint, NaN) is logged as an empty batch, so the view shows a gap, not a stale value.

Cost. ``log_telemetry`` runs on Zenoh's callback threads, so it only checks the record and appends
its numbers to per-vehicle buffers. A background thread drains them and sends each vehicle's
batch column-wise with ``send_columns``: one call per entity per batch instead of one ``log`` per
entity per sample. The file and the live viewer are two recording streams (same application and
recording id, so one recording to Rerun) with their own batch period: 0.1 s for the viewer, so
it stays current, and 1 s for the file, because each batch is a chunk per entity and every chunk
costs about 1 kB in the file and a manifest entry in memory until the footer is written.

Viewers. ``SPAWN`` starts the native viewer (``rerun`` from the installed SDK) and streams to it
over gRPC. ``SERVE`` hosts a gRPC server in this process (a ``RelayServerSink`` on 127.0.0.1; it
buffers for late viewers and stops with the sink) and the web viewer's files from a child ``rerun
--serve-web`` process (the SDK's in-process web server cannot be stopped), and exposes ``url``.
"""

from __future__ import annotations

import atexit
import contextlib
import enum
import itertools
import logging
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import weakref
from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

if TYPE_CHECKING:
    from groundstation.link import TelemetryRecord

log = logging.getLogger(__name__)

TIMELINE = "sample_time"
WORLD = "world"
WORLD_FRAME = "tf#/world"  # the implicit transform frame of the `world` entity
OBSTACLES = f"{WORLD}/obstacles"

DEFAULT_VIEWER_PORT = 9876  # the native viewer's default gRPC port (SPAWN)
DEFAULT_WEB_PORT = 9090  # the web viewer's default HTTP port (SERVE)
LIVE_BATCH_PERIOD_S = 0.1
FILE_BATCH_PERIOD_S = 1.0
FLOWN_MIN_STEP_M = 0.05
FLOWN_MAX_POINTS = 2000
FLOWN_PERIOD_S = 0.5
PLOT_WINDOW_S = 30.0

# The 3D view's camera frames the mission's volume from outside: the planned paths, the
# obstacles and the vehicles' first positions (on the ground, so the hanging loads are in too),
# grown by a margin for the airframes around their paths. It looks from the south-south-west
# (bearing 200 deg), 50 deg above the horizon, down into lanes between walls, from just far
# enough that the volume fits a 50 deg cone (Rerun's eye is about 55 deg vertically).
_VIEW_MARGIN_M = 0.4
_MIN_FRAMED_HALF_SIZE_M = 1.0  # one vehicle on the ground still shows its surroundings
_EYE_BEARING_RAD = math.radians(200.0)
_EYE_ELEVATION_RAD = math.radians(50.0)
_EYE_FIT_HALF_ANGLE_RAD = math.radians(25.0)
_UP_NED = (0.0, 0.0, -1.0)
# The camera moves again only when the volume outgrows the framed one by more than this.
_REFRAME_SLACK_M = 0.25
_Box = tuple[np.ndarray, np.ndarray]  # an axis-aligned box: (min, max) corners, NED [m]

_FLUSH_TIMEOUT_S = 2.0
_START_TIMEOUT_S = 10.0
_ARM_M = 0.17  # the reference airframe's arm: the scene's sizes are in proportion to it
_BODY_HALF_SIZES_M = (_ARM_M, _ARM_M, 0.03)
# Sizes in metres, not UI points, so lines thin out with distance as the airframe does. Next
# to the 0.34 m body: the plan a pale band 2 cm wide, the flown path a 1.2 cm line on it (both
# show where they coincide), the load's path 0.8 cm, the cable 0.8 cm, the load an 8 cm sphere.
# With the mission framed a path is a pixel or two wide, beside a vehicle a few pixels.
_AXES_LENGTH_M = 1.75 * _ARM_M
_LOAD_RADIUS_M = 0.04
_CABLE_RADIUS_M = 0.004
_PLAN_RADIUS_M = 0.01
_FLOWN_RADIUS_M = 0.006
_LOAD_PATH_RADIUS_M = 0.004
_PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (23, 190, 207),
)
# (path under plots/vehicle{id}, legend label); the order is the blueprint's and the drain's.
_SCALARS = (
    ("load_angle/phi_deg", "phi"),
    ("load_angle/theta_deg", "theta"),
    ("tracking_error_m", "tracking error"),
    ("position/north_m", "north"),
    ("position/east_m", "east"),
    ("position/down_m", "down"),
    ("setpoint/north_m", "north setpoint"),
    ("setpoint/east_m", "east setpoint"),
    ("setpoint/down_m", "down setpoint"),
    ("latency_ms", "latency"),
)
_AXES = ("north", "east", "down")
# A buffered sample is one flat float tuple: sample time, position (3), quaternion wxyz (4),
# load position (3), reference position (3), load angles (2), latency, load valid.
_ROW_LEN = 18

_TRANSLATION = rr.Transform3D.descriptor_translation()
_QUATERNION = rr.Transform3D.descriptor_quaternion()
_POSITIONS = rr.Points3D.descriptor_positions()
_STRIPS = rr.LineStrips3D.descriptor_strips()
_SCALAR = rr.Scalars.descriptor_scalars()


class ViewerMode(enum.Enum):
    SPAWN = "spawn"  # start the native viewer and stream to it
    SERVE = "serve"  # host a gRPC server and the web viewer; see RerunSink.url
    NONE = "none"  # recording file only


def vehicle_path(vehicle_id: int) -> str:
    return f"{WORLD}/vehicle{vehicle_id}"


def plots_path(vehicle_id: int) -> str:
    return f"plots/vehicle{vehicle_id}"


@dataclass
class _Vehicle:
    """A vehicle's state within one channel."""

    vehicle_id: int
    rows: list[tuple[float, ...]] = field(default_factory=list)
    scene_logged: bool = False
    position_framed: bool = False  # its first position is in the mission volume
    flown: deque[list[float]] = field(default_factory=lambda: deque(maxlen=FLOWN_MAX_POINTS))
    swept: deque[list[float]] = field(default_factory=lambda: deque(maxlen=FLOWN_MAX_POINTS))
    flown_dirty: bool = False
    flown_time_ns: int | None = None
    flown_logged_ns: int | None = None
    empty_paths: set[str] = field(default_factory=set)  # entities whose last row is empty


@dataclass
class _Channel:
    """One recording stream with its own batching. The live viewer gets small, frequent batches;
    the file big ones, because every batch is one chunk per entity, and a chunk costs about 1 kB
    in the file and a manifest entry in memory until the footer is written."""

    name: str
    stream: rr.RecordingStream
    period_s: float
    vehicles: dict[int, _Vehicle] = field(default_factory=dict)
    blueprint_ids: list[int] = field(default_factory=list)
    layout_stale: bool = False  # the next drain sends the blueprint again
    due_s: float = 0.0  # monotonic time of the next drain


class RerunSink:
    """Turns telemetry into a live Rerun view and/or an ``.rrd`` recording (see the module doc).

    Thread-safe; ``log_telemetry`` never blocks on Rerun. Use as a context manager, or call
    ``close()``: it flushes, writes the file's footer, stops the servers, and is idempotent.

    The file and the live viewer are two recording streams with the same application and
    recording id (one recording to Rerun): the viewer gets a batch every
    ``live_batch_period_s`` (0.1 s), the file one every second.
    """

    url: str | None  # SERVE: the web viewer, connected to this sink's gRPC server
    grpc_url: str | None  # the gRPC endpoint a native viewer can open (`rerun <grpc_url>`)

    def __init__(
        self,
        *,
        application_id: str = "loadlift",
        recording_path: Path | None,
        viewer: ViewerMode,
        vehicle_ids: Sequence[int],
        cable_length_m: float | None = None,
        suspended_load: bool = True,
        consensus: bool = False,
        web_port: int | None = None,
        grpc_port: int | None = None,
        live_batch_period_s: float = LIVE_BATCH_PERIOD_S,
    ) -> None:
        """``grpc_port``: SPAWN, the viewer's port (default 9876; a viewer already running there
        is reused); SERVE, this process's gRPC server (default: a free port). ``web_port``:
        SERVE, the web viewer (default 9090 if free, else a free port). ``cable_length_m`` places
        the load from its angles when a sample has angles but no load position.
        ``suspended_load``: the vehicles carry a load on a cable, so the viewer gets the
        load-angle panel. ``consensus``: the mission has followers, so the viewer gets their
        sync-error panel."""
        viewer = ViewerMode(viewer)
        if cable_length_m is not None and not (
            math.isfinite(cable_length_m) and cable_length_m > 0.0
        ):
            raise ValueError(f"cable_length_m must be positive and finite, got {cable_length_m}")
        for name, port in (("web_port", web_port), ("grpc_port", grpc_port)):
            if port is not None and not 1 <= port <= 65535:
                raise ValueError(f"{name} must be in 1..65535, got {port}")
        if not 0.0 < live_batch_period_s <= FILE_BATCH_PERIOD_S:
            raise ValueError(
                f"live_batch_period_s must be in (0, {FILE_BATCH_PERIOD_S}],"
                f" got {live_batch_period_s}"
            )
        ids = sorted({_check_vehicle_id(v) for v in vehicle_ids})

        self.url = None
        self.grpc_url = None
        self.recording_path = Path(recording_path) if recording_path is not None else None
        self._consensus = consensus
        self._suspended_load = suspended_load
        self.viewer = viewer
        self._cable_length_m = cable_length_m
        self._lock = threading.Lock()  # guards buffers and counters (held for microseconds)
        self._send_lock = threading.Lock()  # serialises drains: one batch at a time into Rerun
        self._volume: _Box | None = None  # the mission volume seen so far
        self._framed: _Box | None = None  # the volume the last blueprint's camera frames
        self._warned: set[str] = set()
        self._closed = False
        self._stop = threading.Event()
        self._web_viewer: weakref.finalize[Any, Any] | None = None
        self._counts = {"records": 0, "rejected": 0, "batches": 0, "send_errors": 0}
        self._send_s = 0.0
        self._channels: list[_Channel] = []

        recording_id = uuid.uuid4()
        if self.recording_path is not None:
            stream = rr.RecordingStream(application_id, recording_id=recording_id)
            stream.set_sinks(rr.FileSink(self.recording_path))
            self._channels.append(_Channel("file", stream, FILE_BATCH_PERIOD_S))
        if viewer is not ViewerMode.NONE:
            stream = rr.RecordingStream(
                application_id,
                recording_id=recording_id,
                batcher_config=rr.ChunkBatcherConfig.LOW_LATENCY(),
            )
            live_sink: rr.GrpcSink | rr.RelayServerSink | None
            if viewer is ViewerMode.SPAWN:
                live_sink = self._spawn_viewer(stream, grpc_port or DEFAULT_VIEWER_PORT)
            else:
                live_sink = self._serve(stream, grpc_port, web_port)
            if live_sink is not None:
                self._channels.append(_Channel("live", stream, live_batch_period_s))
        if not self._channels:
            self._warn_once("no-sink", "Rerun sink has neither a recording file nor a viewer")
            self._closed = True
            return

        for channel in self._channels:
            channel.blueprint_ids = list(ids)
            self._send_blueprint(channel)
            channel.stream.log(WORLD, rr.ViewCoordinates.FRD, static=True)
            for vehicle_id in ids:
                vehicle = channel.vehicles[vehicle_id] = _Vehicle(vehicle_id)
                self._log_vehicle_scene(channel, vehicle)

        self._thread = threading.Thread(target=self._run, name="rerun-sink", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    # --- public API -----------------------------------------------------------------------

    def log_obstacles(self, boxes: Sequence[tuple[Sequence[float], Sequence[float]]]) -> None:
        """Axis-aligned boxes ``(min_ned_m, max_ned_m)`` -> ``world/obstacles`` (static)."""
        mins = np.zeros((len(boxes), 3))
        maxs = np.zeros((len(boxes), 3))
        for i, (lo, hi) in enumerate(boxes):
            mins[i], maxs[i] = _vector3(f"boxes[{i}].min", lo), _vector3(f"boxes[{i}].max", hi)
            if np.any(maxs[i] < mins[i]):
                raise ValueError(f"boxes[{i}]: max {maxs[i].tolist()} below min {mins[i].tolist()}")
        if self._closed:
            return
        obstacles = rr.Boxes3D(
            centers=(mins + maxs) / 2.0,
            half_sizes=(maxs - mins) / 2.0,
            colors=[(230, 90, 70, 110)],
            fill_mode=rr.components.FillMode.Solid,
        )
        for channel in self._channels:
            channel.stream.log(OBSTACLES, obstacles, static=True)
        if len(boxes):
            self._frame(np.concatenate([mins, maxs]))

    def log_plan(self, vehicle_id: int, positions_ned_m: np.ndarray) -> None:
        """The planned path (N x 3, NED) -> ``world/vehicle{id}/plan`` (static; a new plan
        replaces the old one)."""
        vehicle_id = _check_vehicle_id(vehicle_id)
        points = np.asarray(positions_ned_m, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError(f"positions_ned_m must be N x 3 with N >= 2, got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("positions_ned_m must be finite")
        if self._closed:
            return
        strip = rr.LineStrips3D([points], colors=[_shade(vehicle_id, 0.5)], radii=[_PLAN_RADIUS_M])
        for channel in self._channels:
            with self._lock:
                channel.vehicles.setdefault(vehicle_id, _Vehicle(vehicle_id))
            channel.stream.log(
                f"{vehicle_path(vehicle_id)}/plan",
                strip,
                rr.CoordinateFrame(WORLD_FRAME),
                static=True,
            )
        self._frame(points)

    def log_sync_error(
        self, vehicle_id: int, sample_unix_s: np.ndarray, sync_error_m: np.ndarray
    ) -> None:
        """A consensus follower's synchronization error over time ->
        ``plots/vehicle{id}/sync_error_m`` (one column-wise send)."""
        vehicle_id = _check_vehicle_id(vehicle_id)
        times = np.asarray(sample_unix_s, dtype=np.float64)
        errors = np.asarray(sync_error_m, dtype=np.float64)
        if times.shape != errors.shape or times.ndim != 1:
            raise ValueError(f"times {times.shape} and errors {errors.shape} must be equal 1-D")
        keep = np.isfinite(times) & np.isfinite(errors)
        if self._closed or not keep.any():
            return
        nanos = (times[keep] * 1e9).astype("datetime64[ns]")
        for channel in self._channels:
            channel.stream.send_columns(
                f"{plots_path(vehicle_id)}/sync_error_m",
                indexes=[rr.TimeColumn(TIMELINE, timestamp=nanos)],
                columns=rr.Scalars.columns(scalars=errors[keep]),
            )

    def log_telemetry(self, record: TelemetryRecord) -> None:
        """Buffer one sample; the sink's thread sends it within a batch period.

        Cheap and non-blocking (safe on Zenoh's callback threads). A sample with a non-finite or
        missing time, position or attitude is dropped and counted (``stats["rejected"]``)."""
        if self._closed:
            return
        try:
            t = record.telemetry
            vehicle_id = int(t.vehicle_id)
            sample_s = float(t.sample_unix_s)
            row = (
                sample_s,
                *map(float, t.position_ned_m),
                *map(float, t.quaternion_wxyz),
                *map(float, t.load_position_ned_m),
                *map(float, t.reference_position_ned_m),
                *map(float, t.load_angles_rad),
                float(record.arrival_unix_s) - sample_s,
                1.0 if t.load_valid else 0.0,
            )
            valid = (
                len(row) == _ROW_LEN
                and 1 <= vehicle_id <= 255
                and all(math.isfinite(v) for v in row[:8])
                and row[4] ** 2 + row[5] ** 2 + row[6] ** 2 + row[7] ** 2 > 1e-12
            )
        except (AttributeError, TypeError, ValueError, OverflowError):
            valid = False
        with self._lock:
            if not valid:
                self._counts["rejected"] += 1
            else:
                for channel in self._channels:
                    vehicle = channel.vehicles.get(vehicle_id)
                    if vehicle is None:
                        vehicle = channel.vehicles[vehicle_id] = _Vehicle(vehicle_id)
                    vehicle.rows.append(row)
                self._counts["records"] += 1
        if not valid:
            self._warn_once(
                "rejected", "Rerun sink dropped telemetry with a bad vehicle id, time or pose"
            )

    def flush(self) -> None:
        """Send everything buffered and wait (bounded) until Rerun has written it out."""
        if self._closed:
            return
        self._drain(self._channels, final=False)
        for channel in self._channels:
            self._flush_stream(channel)

    def close(self) -> None:
        """Flush, close the file (footer), stop the servers. Idempotent; bounded in time (a
        spawned viewer that has gone away can cost Rerun's 5 s gRPC shutdown grace; the file
        is closed before)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        atexit.unregister(self.close)
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._drain(self._channels, final=True)
        for channel in self._channels:  # the file first
            self._flush_stream(channel)
            try:
                channel.stream.disconnect()  # file: writes the footer; live: stops gRPC
            except Exception as error:
                self._warn_once(
                    "disconnect", f"Rerun sink: closing the {channel.name} failed: {error}"
                )
        if self._web_viewer is not None:
            self._web_viewer()

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stats(self) -> dict[str, float]:
        """Counters: records accepted and rejected, batches sent, send errors, and the time the
        sink spent preparing and sending batches (``send_s``, all channels)."""
        with self._lock:
            return {**self._counts, "send_s": self._send_s}

    # --- the sink's thread ----------------------------------------------------------------

    def _run(self) -> None:
        tick_s = min(channel.period_s for channel in self._channels)
        while not self._stop.wait(tick_s):
            now = time.monotonic()
            due = [channel for channel in self._channels if now >= channel.due_s - 1e-3]
            for channel in due:
                channel.due_s = now + channel.period_s
            self._drain(due, final=False)

    def _drain(self, channels: Sequence[_Channel], *, final: bool) -> None:
        with self._send_lock:
            with self._lock:
                work = []
                for channel in channels:
                    for vehicle in channel.vehicles.values():
                        if (
                            vehicle.rows
                            or not vehicle.scene_logged
                            or (final and vehicle.flown_dirty)
                        ):
                            work.append((channel, vehicle, vehicle.rows))
                            vehicle.rows = []
            started = time.perf_counter()
            for channel, vehicle, rows in work:
                try:
                    if not vehicle.scene_logged:
                        self._log_vehicle_scene(channel, vehicle)
                    if rows:
                        batch = np.asarray(rows, dtype=np.float64)
                        if not vehicle.position_framed:
                            vehicle.position_framed = True
                            self._frame(batch[:1, 1:4])  # where the vehicle starts
                        self._send_batch(channel.stream, vehicle, batch)
                    self._send_flown(channel.stream, vehicle, final=final)
                except Exception as error:  # never let one bad batch stop the live view
                    with self._lock:
                        self._counts["send_errors"] += 1
                    self._warn_once("send", f"Rerun sink failed to send a batch: {error!r}")
            for channel in channels:
                with self._lock:
                    stale, channel.layout_stale = channel.layout_stale, False
                if stale:
                    try:
                        self._send_blueprint(channel)
                    except Exception as error:
                        with self._lock:
                            self._counts["send_errors"] += 1
                        self._warn_once(
                            "layout", f"Rerun sink failed to send the layout: {error!r}"
                        )
            with self._lock:
                self._send_s += time.perf_counter() - started
                self._counts["batches"] += sum(1 for _, _, rows in work if rows)

    def _send_batch(self, stream: rr.RecordingStream, vehicle: _Vehicle, rows: np.ndarray) -> None:
        sample_s = rows[:, 0]
        position = rows[:, 1:4]
        quaternion = rows[:, 4:8] / np.linalg.norm(rows[:, 4:8], axis=1, keepdims=True)
        load = rows[:, 8:11]
        reference = rows[:, 11:14]
        angles = rows[:, 14:16]
        latency_s = rows[:, 16]
        load_valid = rows[:, 17] > 0.5

        seconds = np.floor(sample_s)  # split so the nanoseconds keep the float's precision
        nanos = seconds.astype(np.int64) * 1_000_000_000 + np.rint(
            (sample_s - seconds) * 1e9
        ).astype(np.int64)
        times = [rr.TimeColumn(TIMELINE, timestamp=nanos.astype("datetime64[ns]"))]
        base = vehicle_path(vehicle.vehicle_id)
        plots = plots_path(vehicle.vehicle_id)
        everywhere = np.ones(len(rows), dtype=bool)

        stream.send_columns(
            base,
            indexes=times,
            columns=[
                rr.components.Translation3DBatch(position).described(_TRANSLATION).partition(),
                rr.components.RotationQuatBatch(quaternion[:, [1, 2, 3, 0]])  # Rerun wants xyzw
                .described(_QUATERNION)
                .partition(),
            ],
        )

        # The load in the body frame (the entity inherits the vehicle transform).
        body_to_ned = _rotation_matrices(quaternion)
        with np.errstate(invalid="ignore"):
            offset_body = np.einsum("nji,nj->ni", body_to_ned, load - position)
        has_load = load_valid & np.isfinite(load).all(axis=1)
        if self._cable_length_m is not None:
            from_angles = load_valid & ~has_load & np.isfinite(angles).all(axis=1)
            offset_body[from_angles] = _suspended_offset(angles[from_angles], self._cable_length_m)
            has_load |= from_angles
        strips = np.zeros((int(has_load.sum()), 2, 3), dtype=np.float32)
        strips[:, 1] = offset_body[has_load]
        load_batch = rr.components.Position3DBatch(offset_body[has_load]).described(_POSITIONS)
        self._send_sparse(stream, vehicle, f"{base}/load", times, load_batch, has_load)
        cable_batch = rr.components.LineStrip3DBatch(strips).described(_STRIPS)
        self._send_sparse(stream, vehicle, f"{base}/cable", times, cable_batch, has_load)

        angles_ok = load_valid & np.isfinite(angles).all(axis=1)
        reference_ok = np.isfinite(reference).all(axis=1)
        latency_ok = np.isfinite(latency_s)
        with np.errstate(invalid="ignore"):
            tracking_error = np.linalg.norm(position - reference, axis=1)
        values = (
            (np.degrees(angles[:, 0]), angles_ok),
            (np.degrees(angles[:, 1]), angles_ok),
            (tracking_error, reference_ok),
            (position[:, 0], everywhere),
            (position[:, 1], everywhere),
            (position[:, 2], everywhere),
            (reference[:, 0], reference_ok),
            (reference[:, 1], reference_ok),
            (reference[:, 2], reference_ok),
            (latency_s * 1e3, latency_ok),
        )
        for (suffix, _), (series, ok) in zip(_SCALARS, values, strict=True):
            batch = rr.components.ScalarBatch(series[ok]).described(_SCALAR)
            self._send_sparse(stream, vehicle, f"{plots}/{suffix}", times, batch, ok)

        for point in position.tolist():  # sequential decimation; plain floats are fastest
            if not vehicle.flown or math.dist(point, vehicle.flown[-1]) >= FLOWN_MIN_STEP_M:
                vehicle.flown.append(point)
                vehicle.flown_dirty = True
        load_world = position[has_load] + np.einsum(
            "nij,nj->ni", body_to_ned[has_load], offset_body[has_load]
        )
        for point in load_world.tolist():
            if not vehicle.swept or math.dist(point, vehicle.swept[-1]) >= FLOWN_MIN_STEP_M:
                vehicle.swept.append(point)
                vehicle.flown_dirty = True
        vehicle.flown_time_ns = int(nanos[-1])

    @staticmethod
    def _send_sparse(
        stream: rr.RecordingStream,
        vehicle: _Vehicle,
        path: str,
        times: list[rr.TimeColumn],
        batch: rr.DescribedComponentBatch,
        present: np.ndarray,
    ) -> None:
        """Rows where ``present`` is False get an empty batch (a gap in the view); a run of
        empty batches is sent once, not every period."""
        if not present.any():
            if path in vehicle.empty_paths:
                return
            vehicle.empty_paths.add(path)
        elif present[-1]:
            vehicle.empty_paths.discard(path)
        else:
            vehicle.empty_paths.add(path)
        stream.send_columns(
            path, indexes=times, columns=[batch.partition(present.astype(np.int32))]
        )

    @staticmethod
    def _send_flown(stream: rr.RecordingStream, vehicle: _Vehicle, *, final: bool) -> None:
        if not vehicle.flown_dirty or vehicle.flown_time_ns is None or len(vehicle.flown) < 2:
            return
        last = vehicle.flown_logged_ns
        if not final and last is not None and vehicle.flown_time_ns - last < FLOWN_PERIOD_S * 1e9:
            return
        at = np.array([vehicle.flown_time_ns], dtype="datetime64[ns]")
        for suffix, path in (("flown", vehicle.flown), ("load_path", vehicle.swept)):
            if len(path) < 2:
                continue
            points = np.array(path, dtype=np.float32)
            stream.send_columns(
                f"{vehicle_path(vehicle.vehicle_id)}/{suffix}",
                indexes=[rr.TimeColumn(TIMELINE, timestamp=at)],
                columns=[
                    rr.components.LineStrip3DBatch(points[np.newaxis])
                    .described(_STRIPS)
                    .partition()
                ],
            )
        vehicle.flown_logged_ns = vehicle.flown_time_ns
        vehicle.flown_dirty = False

    def _log_vehicle_scene(self, channel: _Channel, vehicle: _Vehicle) -> None:
        """Static parts of a vehicle: body, styles, frames, plot legends; and the blueprint when
        the vehicle was not declared up front."""
        vehicle_id = vehicle.vehicle_id
        base = vehicle_path(vehicle_id)
        color = _PALETTE[(vehicle_id - 1) % len(_PALETTE)]
        stream = channel.stream
        stream.log(base, rr.TransformAxes3D(_AXES_LENGTH_M), static=True)
        body = rr.Boxes3D(
            half_sizes=[_BODY_HALF_SIZES_M], colors=[color], labels=[f"vehicle{vehicle_id}"]
        )
        stream.log(f"{base}/body", body, static=True)
        stream.log(
            f"{base}/load",
            rr.Points3D.from_fields(radii=[_LOAD_RADIUS_M], colors=[color]),
            static=True,
        )
        stream.log(
            f"{base}/cable",
            rr.LineStrips3D.from_fields(radii=[_CABLE_RADIUS_M], colors=[(200, 200, 200)]),
            static=True,
        )
        stream.log(
            f"{base}/flown",
            rr.CoordinateFrame(WORLD_FRAME),
            rr.LineStrips3D.from_fields(radii=[_FLOWN_RADIUS_M], colors=[color]),
            static=True,
        )
        stream.log(
            f"{base}/load_path",
            rr.CoordinateFrame(WORLD_FRAME),
            rr.LineStrips3D.from_fields(
                radii=[_LOAD_PATH_RADIUS_M], colors=[_shade(vehicle_id, 0.6)]
            ),
            static=True,
        )
        plots = plots_path(vehicle_id)
        for suffix, label in _SCALARS:
            shade = _shade(vehicle_id, 0.45) if suffix.startswith("setpoint/") else color
            stream.log(
                f"{plots}/{suffix}",
                rr.SeriesLines(names=[f"vehicle{vehicle_id} {label}"], colors=[shade]),
                static=True,
            )
        vehicle.scene_logged = True
        if vehicle_id not in channel.blueprint_ids:
            with self._lock:
                channel.blueprint_ids = sorted([*channel.blueprint_ids, vehicle_id])
                channel.layout_stale = True

    # --- the layout -----------------------------------------------------------------------

    def _frame(self, points_ned_m: np.ndarray) -> None:
        """Add points to the mission volume. When it outgrows the volume the camera frames,
        each channel's next drain sends the blueprint again, its camera framing all of it; one
        drain gathers what arrives together (obstacles and first positions at the start, every
        vehicle's plan before the move) into one new layout."""
        with self._lock:
            self._volume = _grown(self._volume, points_ned_m)
            if self._framed is not None and _within(self._volume, self._framed, _REFRAME_SLACK_M):
                return
            self._framed = self._volume
            for channel in self._channels:
                channel.layout_stale = True

    def _send_blueprint(self, channel: _Channel) -> None:
        with self._lock:
            vehicle_ids, framed = list(channel.blueprint_ids), self._framed
        blueprint = _blueprint(
            vehicle_ids,
            consensus=self._consensus,
            suspended_load=self._suspended_load,
            framed=framed,
        )
        channel.stream.send_blueprint(blueprint, make_active=True, make_default=True)

    # --- viewers --------------------------------------------------------------------------

    def _spawn_viewer(self, stream: rr.RecordingStream, port: int) -> rr.GrpcSink | None:
        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            self._warn_once(
                "spawn",
                "no display (DISPLAY and WAYLAND_DISPLAY unset): not spawning the Rerun viewer;"
                " recording continues",
            )
            return None
        try:
            rr.spawn(
                port=port,
                connect=False,
                hide_welcome_screen=True,
                executable_path=_rerun_executable(),
                recording=stream,
            )
        except Exception as error:
            self._warn_once(
                "spawn", f"cannot spawn the Rerun viewer ({error}); recording continues"
            )
            return None
        if not _wait_until(lambda: _accepts_connections(port), 2.0):
            self._warn_once(
                "spawn", f"the Rerun viewer is not listening on port {port}; recording continues"
            )
            return None
        self.grpc_url = f"rerun+http://127.0.0.1:{port}/relay"
        sink = rr.GrpcSink(self.grpc_url)
        stream.set_sinks(sink)
        return sink

    def _serve(
        self, stream: rr.RecordingStream, grpc_port: int | None, web_port: int | None
    ) -> rr.RelayServerSink | None:
        """A gRPC server in this process (buffers for late viewers, stops with the stream) and
        the web viewer's files from a child ``rerun --serve-web``."""
        port = grpc_port or _free_port()
        try:
            sink = rr.RelayServerSink(bind_ip="127.0.0.1", port=port)
            stream.set_sinks(sink)
        except Exception as error:
            self._warn_once("serve", f"cannot host the Rerun gRPC server: {error}")
            return None
        if not _wait_until(lambda: _accepts_connections(port), _START_TIMEOUT_S):
            self._warn_once("serve", f"the Rerun gRPC server did not start on port {port}")
            return None
        self.grpc_url = f"rerun+http://127.0.0.1:{port}/relay"
        self._start_web_viewer(self.grpc_url, web_port)
        return sink

    def _start_web_viewer(self, grpc_url: str, web_port: int | None) -> None:
        if web_port is None:
            web_port = DEFAULT_WEB_PORT if _port_free(DEFAULT_WEB_PORT) else _free_port()
        executable = _rerun_executable()
        if executable is None:
            self._warn_once("serve", "cannot find the `rerun` executable to serve the web viewer")
            return
        output = tempfile.TemporaryFile()  # noqa: SIM115 - lives with the child, see _stop_process
        command = [executable, "--serve-web", "--bind", "127.0.0.1"]
        command += ["--web-viewer-port", str(web_port), grpc_url]
        try:
            process = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=output,
                stderr=subprocess.STDOUT,
                env={**os.environ, "RERUN_APP_ONLY": "true"},
            )
        except OSError as error:
            output.close()
            self._warn_once("serve", f"cannot start the Rerun web viewer: {error}")
            return
        # Stops the child even if close() is never called (garbage collection or exit).
        self._web_viewer = weakref.finalize(self, _stop_process, process, output)
        started = _wait_until(
            lambda: process.poll() is not None or _accepts_connections(web_port), _START_TIMEOUT_S
        )
        if not started or process.poll() is not None:
            output.seek(0)
            tail = output.read()[-600:].decode(errors="replace").strip()
            self._web_viewer()
            self._warn_once(
                "serve", f"the Rerun web viewer did not start on port {web_port}: {tail}"
            )
            return
        self.url = f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"

    # --- helpers --------------------------------------------------------------------------

    def _flush_stream(self, channel: _Channel) -> None:
        try:
            channel.stream.flush(timeout_sec=_FLUSH_TIMEOUT_S)
        except Exception as error:  # e.g. a viewer that went away
            self._warn_once(
                f"flush-{channel.name}", f"Rerun sink: {channel.name} flush incomplete: {error}"
            )

    def _warn_once(self, key: str, message: str) -> None:
        with self._lock:
            if key in self._warned:
                return
            self._warned.add(key)
        log.warning(message)


# --- pure helpers -------------------------------------------------------------------------------


def _check_vehicle_id(vehicle_id: int) -> int:
    if isinstance(vehicle_id, bool) or not isinstance(vehicle_id, int | np.integer):
        raise ValueError(f"vehicle_id must be an integer, got {vehicle_id!r}")
    if not 1 <= int(vehicle_id) <= 255:
        raise ValueError(f"vehicle_id must be in 1..255, got {vehicle_id}")
    return int(vehicle_id)


def _vector3(name: str, value: Sequence[float]) -> np.ndarray:
    vector = np.asarray(value, dtype=np.float64)
    if vector.shape != (3,) or not np.isfinite(vector).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return vector


def _rotation_matrices(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), N x 4 -> rotation matrices N x 3 x 3 (body -> world)."""
    w, x, y, z = q_wxyz.T
    r = np.empty((len(q_wxyz), 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def _suspended_offset(angles_rad: np.ndarray, cable_length_m: float) -> np.ndarray:
    """Load angles (phi_L, theta_L), N x 2 -> load offset in the suspension (= body) frame,
    ``l [cos(phi) sin(theta), -sin(phi), cos(theta) cos(phi)]`` (docs/conventions.md)."""
    phi, theta = angles_rad[:, 0], angles_rad[:, 1]
    return cable_length_m * np.stack(
        [np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(theta) * np.cos(phi)], axis=1
    )


def _shade(vehicle_id: int, toward_white: float) -> tuple[int, int, int]:
    r, g, b = _PALETTE[(vehicle_id - 1) % len(_PALETTE)]
    return tuple(int(c + (255 - c) * toward_white) for c in (r, g, b))  # type: ignore[return-value]


def _grown(box: _Box | None, points_ned_m: np.ndarray) -> _Box:
    """The smallest axis-aligned box holding ``box`` and the points (N x 3)."""
    points = np.asarray(points_ned_m, dtype=np.float64).reshape(-1, 3)
    low, high = points.min(axis=0), points.max(axis=0)
    if box is None:
        return low, high
    return np.minimum(box[0], low), np.maximum(box[1], high)


def _within(inner: _Box, outer: _Box, slack_m: float) -> bool:
    return bool(np.all(inner[0] >= outer[0] - slack_m) and np.all(inner[1] <= outer[1] + slack_m))


def _eye_controls(box: _Box) -> rrb.EyeControls3D:
    """A camera outside the box (grown by the margin), looking at its centre from the
    south-south-west and above, just far enough that every corner lies within the fit angle of
    its line of sight."""
    low, high = box[0] - _VIEW_MARGIN_M, box[1] + _VIEW_MARGIN_M
    centre = (low + high) / 2.0
    half_sizes = np.maximum((high - low) / 2.0, _MIN_FRAMED_HALF_SIZE_M)
    towards_eye = np.array(
        [
            math.cos(_EYE_BEARING_RAD) * math.cos(_EYE_ELEVATION_RAD),
            math.sin(_EYE_BEARING_RAD) * math.cos(_EYE_ELEVATION_RAD),
            -math.sin(_EYE_ELEVATION_RAD),
        ]
    )
    corners = half_sizes * np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    nearer = corners @ towards_eye  # how much nearer the eye than the centre each corner is
    across = np.linalg.norm(corners - np.outer(nearer, towards_eye), axis=1)
    distance_m = float(np.max(across / math.tan(_EYE_FIT_HALF_ANGLE_RAD) + nearer))
    return rrb.EyeControls3D(
        position=centre + distance_m * towards_eye, look_target=centre, eye_up=_UP_NED
    )


def _blueprint(
    vehicle_ids: Sequence[int], *, consensus: bool, suspended_load: bool, framed: _Box | None
) -> rrb.Blueprint:
    """3D world on the left, its camera framing ``framed`` (the mission volume; Rerun frames
    what it has while that is unknown); on the right the time series of every vehicle, last
    30 s. Panels only for what the mission has: load angles with a suspended load, the
    consensus sync error with followers. The selection panel starts collapsed, leaving its
    width to the views."""
    window = rrb.VisibleTimeRange(
        TIMELINE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-PLOT_WINDOW_S),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )

    def series(name: str, *suffixes: str) -> rrb.TimeSeriesView:
        contents = [f"+ /{plots_path(v)}/{s}" for v in vehicle_ids for s in suffixes]
        return rrb.TimeSeriesView(
            origin="/plots", contents=contents, name=name, time_ranges=[window]
        )

    per_axis = [
        series(f"{axis}: setpoint vs state [m]", f"position/{axis}_m", f"setpoint/{axis}_m")
        for axis in _AXES
    ]
    plots: list[rrb.Container | rrb.View] = [
        *([series("Load angles [deg]", "load_angle/**")] if suspended_load else []),
        series("Tracking error [m]", "tracking_error_m"),
        rrb.Tabs(*per_axis, name="Setpoint vs state"),
        series("Link latency [ms]", "latency_ms"),
        *(
            [series("Consensus: sync error to leader + offset [m]", "sync_error_m")]
            if consensus
            else []
        ),
    ]
    world = rrb.Spatial3DView(
        origin=f"/{WORLD}",
        name="World (NED)",
        eye_controls=_eye_controls(framed) if framed is not None else None,
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, rrb.Vertical(*plots), column_shares=[3, 2]),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE),
    )


def _rerun_executable() -> str | None:
    """The ``rerun`` binary shipped with the installed SDK (its CLI package), else PATH."""
    try:
        import rerun_cli
    except ImportError:
        return shutil.which("rerun")
    folder = Path(rerun_cli.__file__).parent
    suffix = ".exe" if sys.platform.startswith("win") else ""
    for candidate in (
        folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun",
        folder / f"rerun{suffix}",
    ):
        if candidate.is_file():
            return str(candidate)
    return shutil.which("rerun")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _port_free(port: int) -> bool:
    with socket.socket() as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _accepts_connections(port: int) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.2)
        try:
            probe.connect(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _wait_until(condition: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _stop_process(process: subprocess.Popen[bytes], output: IO[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            process.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=2.0)
    output.close()


# --- reading recordings back (tests, tools) ---------------------------------------------------


@dataclass(frozen=True)
class RecordedComponent:
    """One component of one entity as read back from an ``.rrd`` file, rows sorted by time."""

    entity_path: str  # e.g. "/world/vehicle1"
    component: str  # e.g. "Points3D:positions"
    times_ns: np.ndarray | None  # int64 Unix nanoseconds on the timeline; None for static data
    rows: list[Any]  # per row, the component batch as Python values (a list per row)


@dataclass(frozen=True)
class RecordedView:
    """A view declared in the file's blueprint."""

    name: str  # e.g. "World (NED)"
    kind: str  # Rerun's view class: "3D", "TimeSeries", ...
    origin: str  # e.g. "/world"
    contents: list[str]  # the view's entity queries
    eye_position: list[float] | None = None  # a 3D view's camera, in the origin's frame
    eye_look_target: list[float] | None = None


@dataclass(frozen=True)
class RecordingContents:
    application_id: str
    components: dict[tuple[str, str], RecordedComponent]
    views: list[RecordedView]  # from every blueprint in the file, in the order they were sent

    def entity_paths(self) -> set[str]:
        return {path for path, _ in self.components}


def read_recording(path: Path | str, *, timeline: str = TIMELINE) -> RecordingContents:
    """Read an ``.rrd`` file with Rerun's own reader (``rerun.chunk.RrdReader``): every data
    component of the first recording (temporal rows on ``timeline``, or static) and the views of
    its blueprints."""
    reader = RrdReader(path)
    stores = reader.recordings()
    if not stores:
        raise ValueError(f"{path}: no recording in the file")
    components = _read_components(reader.stream(store=stores[0]), timeline)
    sent: list[tuple[int, RecordedView]] = []
    for store in reader.blueprints():
        # The file keeps no order between blueprints; their log time tells when each was sent.
        declared = _read_components(reader.stream(store=store), "log_time")

        def last(entity: str, component: str, declared: dict = declared) -> list[Any]:
            found = declared.get((entity, component))
            return found.rows[-1] if found is not None and found.rows else []

        for entity, component in declared:
            if component == "ViewBlueprint:class_identifier":
                eye = f"{entity}/EyeControls3D"
                times = declared[(entity, component)].times_ns
                sent_ns = int(times.min()) if times is not None and len(times) else 0
                view = RecordedView(
                    name=next(iter(last(entity, "ViewBlueprint:display_name")), ""),
                    kind=next(iter(last(entity, component)), ""),
                    origin=next(iter(last(entity, "ViewBlueprint:space_origin")), ""),
                    contents=list(last(f"{entity}/ViewContents", "ViewContents:query")),
                    eye_position=next(iter(last(eye, "EyeControls3D:position")), None),
                    eye_look_target=next(iter(last(eye, "EyeControls3D:look_target")), None),
                )
                sent.append((sent_ns, view))
    views = [view for _, view in sorted(sent, key=lambda pair: pair[0])]
    return RecordingContents(stores[0].application_id, components, views)


def _read_components(
    chunks: Iterable[Any], timeline: str
) -> dict[tuple[str, str], RecordedComponent]:
    parts: dict[tuple[str, str], list[tuple[np.ndarray | None, list[Any]]]] = defaultdict(list)
    for chunk in chunks:
        batch = chunk.to_record_batch()
        times = None
        if not chunk.is_static:
            if timeline not in batch.schema.names:
                continue
            column = batch.column(batch.schema.get_field_index(timeline))
            times = np.asarray(column.to_numpy(zero_copy_only=False)).astype(np.int64)
        for index, field_ in enumerate(batch.schema):
            metadata = field_.metadata or {}
            if metadata.get(b"rerun:kind") != b"data":
                continue
            component = metadata.get(b"rerun:component", field_.name.encode()).decode()
            parts[(chunk.entity_path, component)].append((times, batch.column(index).to_pylist()))
    components = {}
    for (entity, component), found in parts.items():
        temporal = [(t, rows) for t, rows in found if t is not None]
        if temporal:
            times = np.concatenate([t for t, _ in temporal])
            rows = [row for _, chunk_rows in temporal for row in chunk_rows]
            order = np.argsort(times, kind="stable")
            components[(entity, component)] = RecordedComponent(
                entity, component, times[order], [rows[i] for i in order]
            )
        else:
            rows = [row for _, chunk_rows in found for row in chunk_rows]
            components[(entity, component)] = RecordedComponent(entity, component, None, rows)
    return components


def recorded_entity_paths(path: Path | str) -> set[str]:
    """Entity paths (``/world/vehicle1``, ...) that carry data in an ``.rrd`` file."""
    return read_recording(path).entity_paths()


def verify_recording(path: Path | str) -> str:
    """Run the SDK's own ``rerun rrd verify`` on a recording: every chunk must decode as its
    declared Rerun type and the footer must be there. Returns the tool's report; raises
    ``ValueError`` when the file does not verify."""
    executable = _rerun_executable()
    if executable is None:
        raise RuntimeError("cannot find the `rerun` executable")
    result = subprocess.run(
        [executable, "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "RERUN_APP_ONLY": "true"},
    )
    report = (result.stdout + result.stderr).strip()
    if result.returncode != 0 or "1 file verified without error" not in report:
        raise ValueError(f"{path}: `rerun rrd verify` failed: {report}")
    return report
