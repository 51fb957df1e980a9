"""The web viewer in a real browser: a flight through the maze mission, served by the sink as
``--viewer serve`` serves it, opened in headless Chromium (Playwright driving Debian's
``chromium``; WebGL on SwiftShader), looked at as a user would.

What the viewer shows is read two ways. Its widgets (egui, drawn into one canvas) come from the
viewer's own AccessKit tree, which the web viewer hands out through its inspection hook
(``egui_inspection``'s ``GetTree``, MessagePack). The 3D view's pixels come from a screenshot of
the view's rectangle in that tree.

Skips, saying why, where Playwright is not installed or no Chromium is found
(``$LOADLIFT_CHROMIUM``, else ``chromium`` on PATH); CI installs Debian's ``chromium``
(``.ci/run``)."""

from __future__ import annotations

import io
import itertools
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np
import pytest

from groundstation.link import TelemetryRecord
from groundstation.mission import load_mission
from groundstation.viz.rerun_sink import RerunSink, ViewerMode
from tests.helpers import free_tcp_port, processes_with
from vehicle.interface import Telemetry, VehicleMode

if TYPE_CHECKING:
    from playwright.sync_api import Page

# Untimed: the render waits have time-outs only, so the browser may run at idle priority.
pytestmark = [pytest.mark.integration, pytest.mark.untimed]

CHROMIUM_ENV = "LOADLIFT_CHROMIUM"
# The last run's screenshot of the whole viewer (out/ is not tracked).
ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts"
# SwiftShader: Chromium's software GPU, so WebGL runs on a machine without one.
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
VIEWPORT = {"width": 1280, "height": 800}
LOAD_TIMEOUT_S = 60.0  # the viewer's 50 MB of WebAssembly compiled on a busy 2-core machine
RENDER_TIMEOUT_S = 60.0
TREE_TIMEOUT_S = 10.0  # one frame of the viewer's, however busy the machine

T0_UNIX_S = 1_750_000_000.0
RATE_HZ = 50.0
SPEED_M_S = 1.0
CABLE_M = 0.6
HOVER_NED_M = np.array([0.0, 0.0, -1.5])  # the maze's take-off point, 1.5 m up
VEHICLE_RGB = (31, 119, 180)  # vehicle 1's colour in the sink's palette
OBSTACLE_RGB = (230, 90, 70)

T = TypeVar("T")


def chromium_executable() -> str | None:
    return os.environ.get(CHROMIUM_ENV) or shutil.which("chromium")


# --- the flight ---------------------------------------------------------------------------------


def maze_plan() -> np.ndarray:
    """The maze mission's waypoints from the hover point, straight lanes between them, N x 3."""
    mission = load_mission("maze")
    corners = [HOVER_NED_M] + [HOVER_NED_M + w for w in mission.trajectory.waypoints_ned_m]
    points = [
        a + (b - a) * s
        for a, b in itertools.pairwise(corners)
        for s in np.linspace(0.0, 1.0, 25, endpoint=False)
    ]
    return np.array([*points, corners[-1]])


def flight(plan: np.ndarray) -> list[TelemetryRecord]:
    """On the ground at the take-off point, then the plan at 1 m/s with the load swinging
    (0.2 rad at 0.64 Hz, the 0.6 m pendulum's frequency) and a few centimetres of tracking
    error."""
    lengths = np.linalg.norm(np.diff(plan, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(lengths)])
    duration_s = along[-1] / SPEED_M_S
    ground = HOVER_NED_M * [1.0, 1.0, 0.0]
    records = []
    for i in range(int(duration_s * RATE_HZ) + 1):
        t_s = i / RATE_HZ
        reference = np.array([np.interp(t_s * SPEED_M_S, along, plan[:, k]) for k in range(3)])
        position = reference + 0.03 * np.array([math.sin(t_s), math.cos(1.3 * t_s), 0.0])
        if i == 0:
            position = reference = ground
        phi, theta = 0.2 * math.sin(4.0 * t_s), 0.2 * math.cos(4.0 * t_s)
        offset = CABLE_M * np.array(
            [math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(theta) * math.cos(phi)]
        )
        telemetry = Telemetry(
            vehicle_id=1,
            seq=i,
            t_s=t_s,
            sample_unix_s=T0_UNIX_S + t_s,
            position_ned_m=tuple(position),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
            quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),  # level, facing north: body axes = NED
            rates_frd_rad_s=(0.0, 0.0, 0.0),
            load_angles_rad=(phi, theta),
            load_rates_rad_s=(0.0, 0.0),
            load_position_ned_m=tuple(position + offset),
            reference_position_ned_m=tuple(reference),
            armed=True,
            mode=VehicleMode.TRACKING,
            flight_mode=0,
            load_valid=True,
            autopilot_connected=True,
            battery_remaining=0.9,
            battery_voltage_v=11.8,
        )
        records.append(TelemetryRecord(telemetry, T0_UNIX_S + t_s + 0.004))
    return records


# --- what the viewer shows ----------------------------------------------------------------------


@dataclass(frozen=True)
class Widget:
    """One node of the viewer's AccessKit tree."""

    role: str  # "button", "pane", "disclosureTriangle", ...
    text: str  # its label, else its value
    box: tuple[float, float, float, float] | None  # x0, y0, x1, y1 in CSS pixels
    panes: tuple[str, ...]  # the labels of the panes it is in, outermost first

    def centre(self) -> tuple[float, float]:
        assert self.box is not None
        return (self.box[0] + self.box[2]) / 2.0, (self.box[1] + self.box[3]) / 2.0


def ui_widgets(page: Page) -> list[Widget]:
    """The viewer's widgets now, from its AccessKit tree: the web viewer's handle
    (``window._handle``) answers ``egui_inspection`` requests, MessagePack both ways; a
    ``GetTree`` reply holds the whole tree as egui drew it in its last frame."""
    import msgpack

    reply = page.evaluate(
        """async ([request, timeoutMs]) => {
            const late = new Promise((_, reject) =>
                setTimeout(() => reject(new Error("no AccessKit tree in time")), timeoutMs));
            const tree = window._handle.inspect(new Uint8Array(request));
            return Array.from(await Promise.race([tree, late]));
        }""",
        [list(msgpack.packb("GetTree")), TREE_TIMEOUT_S * 1e3],
    )
    _, pixels_per_point, update = msgpack.unpackb(bytes(reply), strict_map_key=False)["Tree"]
    assert pixels_per_point == 1.0, "the boxes below are CSS pixels only at 1 pixel per point"
    nodes = {node_id: (node[0], node[-1]) for node_id, node in update[0]}
    children = {child for _, props in nodes.values() for child in props.get("children", [])}
    widgets: list[Widget] = []

    def walk(node_id: int, panes: tuple[str, ...]) -> None:
        role, props = nodes[node_id]
        text = props.get("label") or props.get("value") or ""
        box = props.get("bounds")
        widgets.append(Widget(role, text, tuple(box) if box else None, panes))
        inner = (*panes, text) if role == "pane" else panes
        for child in props.get("children", []):
            if child in nodes:
                walk(child, inner)

    for root in nodes.keys() - children:
        walk(root, ())
    return widgets


def rows_under(widgets: list[Widget], pane: str, parent: str) -> list[str]:
    """The rows a tree pane shows indented under its row ``parent``, as a person reads them:
    below it, to the right of it, up to the next row that is not."""
    rows = sorted(
        (w for w in widgets if pane in w.panes and w.role == "button" and w.box and w.text),
        key=lambda w: w.box[1] if w.box else 0.0,
    )
    heads = [w for w in rows if w.text == parent]
    if not heads or heads[0].box is None:
        return []
    head_x0, head_y1 = heads[0].box[0], heads[0].box[3]
    under = []
    for row in rows:
        assert row.box is not None
        if row.centre()[1] <= head_y1:  # above, or on its row (its hover buttons)
            continue
        if row.box[0] <= head_x0:
            break
        under.append(row.text)
    return under


def wait_for(what: str, probe: Callable[[], T | None], timeout_s: float) -> T:
    """Poll ``probe`` until it returns something, at most ``timeout_s``; each probe waits on the
    browser (a tree or a screenshot takes one frame), so the loop needs no sleep of its own."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = probe()
        if found is not None:
            return found
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


@dataclass(frozen=True)
class ViewPixels:
    """A screenshot of the 3D view. The empty view, background and grid, is grey in either
    theme: its pixels' chroma (largest minus smallest channel) stays below 20. The flight
    brings the colours: the obstacles red (translucent), the vehicle and its paths blue."""

    rgb: np.ndarray  # H x W x 3, uint8

    def coloured(self) -> np.ndarray:
        rgb = self.rgb.astype(np.int16)
        return (rgb.max(axis=2) - rgb.min(axis=2)) >= 40

    def reddish(self) -> np.ndarray:
        r, g, b = np.moveaxis(self.rgb.astype(np.int16), 2, 0)
        return r - np.maximum(g, b) >= 30

    def bluish(self) -> np.ndarray:
        rgb = self.rgb.astype(np.int16)
        return rgb[..., 2] - rgb[..., 0] >= 60

    @staticmethod
    def extent(mask: np.ndarray) -> tuple[float, float, float, float]:
        """Where ``mask`` is set, as fractions of the view: left, top, right, bottom."""
        ys, xs = np.nonzero(mask)
        height, width = mask.shape
        return (
            float(xs.min() / width),
            float(ys.min() / height),
            float((xs.max() + 1) / width),
            float((ys.max() + 1) / height),
        )


def screenshot_view(page: Page, view: Widget, path: Path) -> ViewPixels:
    from PIL import Image

    assert view.box is not None
    x0, y0, x1, y1 = view.box
    png = page.screenshot(clip={"x": x0, "y": y0, "width": x1 - x0, "height": y1 - y0})
    path.write_bytes(png)
    return ViewPixels(np.asarray(Image.open(io.BytesIO(png)).convert("RGB")))


# --- the test -----------------------------------------------------------------------------------


@pytest.mark.timeout(180)
def test_the_served_flight_renders_in_a_browser(
    tmp_path: Path, recwarn: pytest.WarningsRecorder, capfd: pytest.CaptureFixture[str]
) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed")
    pytest.importorskip(
        "msgpack", reason="msgpack (to read the viewer's AccessKit tree) is not installed"
    )
    chromium = chromium_executable()
    if chromium is None:
        pytest.skip(f"no Chromium: set ${CHROMIUM_ENV} or put `chromium` on PATH")
    started = time.monotonic()
    phases: dict[str, float] = {}  # seconds from the start when each step was done

    def done(phase: str) -> None:
        phases[phase] = round(time.monotonic() - started, 1)

    mission = load_mission("maze")
    plan = maze_plan()
    records = flight(plan)
    web_port = free_tcp_port()
    profile = tmp_path / "chromium-profile"
    sink = RerunSink(
        recording_path=None,
        viewer=ViewerMode.SERVE,
        vehicle_ids=[1],
        cable_length_m=CABLE_M,
        web_port=web_port,
        grpc_port=free_tcp_port(),
    )
    try:
        assert sink.url is not None
        # As the ground station logs a mission: obstacles, the first telemetry, the plan
        # before the move, then the flight. The sink's server keeps it all for a late viewer.
        sink.log_obstacles([(o.min_ned_m, o.max_ned_m) for o in mission.obstacles])
        sink.log_telemetry(records[0])
        sink.flush()
        sink.log_plan(1, plan)
        for record in records[1:]:
            sink.log_telemetry(record)
        sink.flush()

        with sync_api.sync_playwright() as playwright:
            context = playwright.chromium.launch_persistent_context(
                profile,
                executable_path=chromium,
                headless=True,
                args=CHROMIUM_ARGS,
                viewport=VIEWPORT,
                device_scale_factor=1,
            )
            try:
                page = context.new_page()
                done("flight served, browser up")
                page.goto(sink.url)
                page.wait_for_function(
                    "() => window._handle !== undefined", timeout=LOAD_TIMEOUT_S * 1e3
                )

                def world_view() -> Widget | None:
                    views = [
                        w
                        for w in ui_widgets(page)
                        if w.role == "pane" and w.text == "World (NED)" and w.box
                    ]
                    return views[0] if views else None

                view = wait_for("the 3D view", world_view, LOAD_TIMEOUT_S)
                done("viewer up")

                def entities() -> list[str] | None:
                    """The blueprint panel's entity tree under the 3D view's row; opens the row
                    when it is closed (each blueprint the sink sends shows it closed again)."""
                    widgets = ui_widgets(page)
                    under = rows_under(widgets, "_blueprint_tree", "World (NED)")
                    if "vehicle1" in under:
                        return under
                    for triangle in widgets:
                        if triangle.text == "Expand" and "_blueprint_tree" in triangle.panes:
                            y = triangle.centre()[1]
                            if any(
                                r.text == "World (NED)" and r.box and r.box[1] <= y <= r.box[3]
                                for r in widgets
                                if "_blueprint_tree" in r.panes
                            ):
                                page.mouse.click(*triangle.centre())
                    return None

                listed = wait_for("vehicle1 under World (NED)", entities, RENDER_TIMEOUT_S)
                done("entities listed")
                page.mouse.move(300, 18)  # onto the top bar: no tooltip over the views

                # The 3D view: wait until the flight is drawn (the obstacles' red, the vehicle's
                # blue) and the picture holds still (the camera does not move between two
                # screenshots), then judge the last one.
                shots: list[ViewPixels] = []

                def drawn() -> ViewPixels | None:
                    path = tmp_path / f"view_{len(shots)}.png"
                    shots.append(screenshot_view(page, view, path))
                    if len(shots) < 2 or shots[-1].rgb.shape != shots[-2].rgb.shape:
                        return None
                    changed = np.any(shots[-1].rgb != shots[-2].rgb, axis=2).mean()
                    pixels = shots[-1]
                    coloured = pixels.reddish().mean() > 0.03 and pixels.bluish().any()
                    return pixels if coloured and changed < 0.001 else None

                pixels = wait_for("the flight in the 3D view", drawn, RENDER_TIMEOUT_S)
                done("flight drawn")
                page.screenshot(path=tmp_path / "viewer.png")
                # Kept past pytest's temporary folders, for a person (or CI's log) to look at.
                ARTIFACTS.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(tmp_path / "viewer.png", ARTIFACTS / "viewer.png")
            finally:
                context.close()
    finally:
        sink.close()

    done("closed")
    stderr = capfd.readouterr().err
    with capfd.disabled():
        print(f"\n[viewer] {phases} s; screenshot kept as {ARTIFACTS / 'viewer.png'}")
    assert processes_with(str(profile)) == [], "Chromium outlived the test"
    assert processes_with(f"--web-viewer-port {web_port}") == [], "the web viewer outlived it"

    # Rerun's current API only: nothing deprecated, from the Python SDK or its Rust core.
    deprecated = [
        str(w.message)
        for w in recwarn
        if issubclass(w.category, DeprecationWarning | FutureWarning)
        and ("rerun" in w.filename or "rerun" in str(w.message).lower())
    ]
    assert deprecated == [], deprecated
    assert "deprecat" not in stderr.lower(), stderr

    # The entity tree lists the flight's entities under the world.
    assert listed[:1] == ["world"] and {"obstacles", "vehicle1"} <= set(listed), listed
    # Content, not an empty view: grey has no chroma; here the obstacles alone tint > 3 % red.
    reddish, bluish = pixels.reddish(), pixels.bluish()
    assert reddish.mean() > 0.03 and bluish.sum() >= 100, (reddish.mean(), bluish.sum())
    # Framed from outside: everything coloured (obstacles, plan, vehicle) sits inside the view
    # with room at every edge, and fills a good part of it, not a speck in the distance.
    left, top, right, bottom = pixels.extent(pixels.coloured())
    extent = (left, top, right, bottom)
    assert min(left, top, 1.0 - right, 1.0 - bottom) >= 0.03, f"cut off at an edge: {extent}"
    assert right - left >= 0.3 and bottom - top >= 0.3, f"too small in the view: {extent}"
