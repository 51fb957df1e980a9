"""The ground station cut off by the network, not killed: it runs as its own host in a network
namespace joined to the vehicles' by a veth pair, and the link goes down mid-trajectory. The
vehicle must notice the silence (its TCP session to the ground station stays open), hold
within its 1 s timeout plus a tick, drift <= 0.5 m, land after its delay; the ground station's
recording, closed normally later, holds everything up to the cut.

Needs root, ``ip`` and network namespaces; marked slow (a full mission, about a minute).
Loss and delay on the link (tc netem) would need the sch_netem kernel module, which this
kernel does not have, so only the cut is tested."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from groundstation.fault_run import Observer, PlantLog, recording_check
from tests.helpers import SimLinkProcess, VehicleProcess, free_tcp_port, wait_until
from tests.integration.test_failsafes import LONG_MISSION
from vehicle.interface import Keys

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def ground_host() -> Iterator[tuple[str, str, str]]:
    """(namespace, root-side veth, the ground host's address)."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for network namespaces")
    tag = f"{random.randrange(16**4):04x}"
    namespace, outside, inside = f"llgs{tag}", f"llva{tag}", f"llvb{tag}"
    subnet = random.randrange(1, 250)
    try:
        _ip("netns", "add", namespace)
        _ip("link", "add", outside, "type", "veth", "peer", "name", inside)
        _ip("link", "set", inside, "netns", namespace)
        _ip("addr", "add", f"10.231.{subnet}.1/30", "dev", outside)
        _ip("link", "set", outside, "up")
        _ip("-n", namespace, "addr", "add", f"10.231.{subnet}.2/30", "dev", inside)
        _ip("-n", namespace, "link", "set", inside, "up")
        _ip("-n", namespace, "link", "set", "lo", "up")
    except subprocess.CalledProcessError as error:
        subprocess.run(["ip", "netns", "del", namespace], capture_output=True)
        pytest.skip(f"cannot set up network namespaces here: {error.stderr.strip()}")
    try:
        yield namespace, outside, f"10.231.{subnet}.2"
    finally:
        subprocess.run(["ip", "link", "del", outside], capture_output=True)
        subprocess.run(["ip", "netns", "del", namespace], capture_output=True)


@pytest.mark.timeout(300)
def test_ground_station_cut_off_mid_trajectory_holds_lands_and_keeps_the_recording(
    sim_factory: Callable[..., SimLinkProcess], ground_host: tuple[str, str, str], tmp_path: Path
) -> None:
    namespace, outside, address = ground_host
    events = tmp_path / "plant.jsonl"
    sim = sim_factory("--events", str(events))
    plant = PlantLog(events)
    mission = tmp_path / "long.toml"
    mission.write_text(LONG_MISSION)
    recording = tmp_path / "cut.rrd"
    ground_endpoint = f"tcp/{address}:{free_tcp_port()}"
    observer_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    observer = Observer(Keys(), observer_endpoint)
    station = subprocess.Popen(
        ["ip", "netns", "exec", namespace, sys.executable, "-m", "groundstation", "run",
         str(mission), "--zenoh-listen", ground_endpoint, "--record", str(recording), "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    vehicle = VehicleProcess(
        1,
        sim.ports.offboard_remote(0),
        ground_endpoint,
        ["--zenoh-connect", observer_endpoint],
    )
    try:

        def vehicle_mode() -> str | None:
            transitions, _ = observer.snapshot()
            return transitions[-1].mode if transitions else None

        if not wait_until(lambda: vehicle_mode() == "TRACKING", 150):
            station.kill()
            out, err = station.communicate()
            pytest.fail(f"never tracking; ground station said:\n{out[-2000:]}\n{err[-3000:]}")
        # The start is scheduled ~1.5 s ahead: about 2 s into the 8 s move. The observer sees
        # modes, not the plan's clock or positions, so the cut is timed from TRACKING.
        time.sleep(3.5)
        cut = time.time()
        _ip("link", "set", outside, "down")

        def first(mode: str) -> float | None:
            transitions, _ = observer.snapshot()
            return next((t.unix_s for t in transitions if t.mode == mode and t.unix_s > cut), None)

        assert wait_until(lambda: first("HOLD") is not None, 5.0), observer.snapshot()[0]
        hold = first("HOLD")
        assert hold is not None
        transitions, _ = observer.snapshot()
        assert next(t for t in transitions if t.mode == "HOLD").failsafe == "groundstation_lost"
        # The heartbeat's silence, not a closed session: the 1 s timeout plus up to a
        # heartbeat period (0.2 s) and a control tick.
        assert 0.75 <= hold - cut <= 1.3
        assert wait_until(lambda: first("LANDING") is not None, 10.0)
        landing = first("LANDING")
        assert landing is not None and 4.8 <= landing - hold <= 5.5
        assert wait_until(lambda: first("IDLE") is not None, 30.0)
        plant.read()
        times, positions, velocities = plant.poses(1)
        at_cut = int(np.argmin(np.abs(times - cut)))
        assert np.linalg.norm(velocities[at_cut]) > 0.3  # it was moving when cut off
        window = (times >= hold) & (times <= landing)
        drift = np.linalg.norm(positions[window] - positions[np.argmax(window)], axis=1)
        assert drift.max() <= 0.5
    finally:
        if station.poll() is None:
            os.killpg(station.pid, signal.SIGINT)  # a normal stop: the recording is closed
            try:
                station.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(station.pid, signal.SIGKILL)
                station.wait()
        code = vehicle.stop()
        observer.close()
    assert code == 0, vehicle.output
    _, telemetry = observer.snapshot()
    record = recording_check(recording, telemetry, cut)
    assert record["readable"], record
    written = record["vehicles"]["1"]
    assert written["missing_before_last_recorded"] == 0
    # Everything up to the cut reached the ground and was written (the last samples were in
    # flight when the link went down).
    assert 0.0 <= written["tail_lost_s"] <= 0.3, json.dumps(record)
