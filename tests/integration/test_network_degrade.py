"""The Zenoh link degraded, not cut: the ground station runs as its own host in a network
namespace joined to the vehicles' by a veth pair, and mid-trajectory the link starts losing
packets at random in both directions. Zenoh runs over TCP, so a lost segment stalls the session
until it is retransmitted (Linux: 200 ms, doubling): on a bad enough link the ground station's
heartbeat stops reaching the vehicle, which must then hold within its 1 s timeout, drift
<= 0.5 m and land, as on a cut; the recording keeps every sample that did reach the ground.

How the link is degraded, and what this kernel cannot do: tc netem (loss and delay) needs
sch_netem, which this kernel does not have (nor any other qdisc or tc action that drops at
random). Its nf_tables does have ``numgen random``, so the loss is an nftables rule in the
ground host's namespace (``nft``, Debian package nftables) dropping that share of the packets
on the veth, both ways: real packet loss in the kernel, on the path Zenoh uses. A fixed added
delay has no such substitute here (no netem; nf_tables cannot hold a packet; its userspace
queue verdict is not built in), so delay is not tested at the network layer: the MAVLink
link's latency is (sim_link's link faults), and TCP retransmission is the delay this loss adds.

Needs root, ``ip``, ``nft`` and network namespaces; marked slow (a full mission, about a
minute)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from groundstation.fault_run import Observer, PlantLog, recording_check
from tests.helpers import SimLinkProcess, VehicleProcess, free_tcp_port, wait_until
from tests.integration.test_failsafes import LONG_MISSION
from tests.integration.test_network_cut import ground_host  # noqa: F401 (a fixture)
from vehicle.interface import Keys

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
# Per packet, each direction: a Wi-Fi link at the edge of its range. At 60 % TCP still got the
# heartbeat through often enough in some runs that the vehicle never went silent for 1 s.
LOSS_PCT = 90


def _nft(namespace: str, script: str) -> None:
    subprocess.run(
        ["ip", "netns", "exec", namespace, "nft", "-f", "-"],
        input=script,
        check=True,
        capture_output=True,
        text=True,
    )


def _degrade(namespace: str, device: str, loss_pct: int) -> None:
    """Drop ``loss_pct`` % of the packets in and out of ``device``, at random (nf_tables)."""
    _nft(
        namespace,
        f"""
        table inet lldegrade {{
            chain inbound {{
                type filter hook input priority 0; policy accept;
                iifname "{device}" numgen random mod 100 < {loss_pct} counter drop
            }}
            chain outbound {{
                type filter hook output priority 0; policy accept;
                oifname "{device}" numgen random mod 100 < {loss_pct} counter drop
            }}
        }}
        """,
    )


def _dropped(namespace: str) -> int:
    out = subprocess.run(
        ["ip", "netns", "exec", namespace, "nft", "list", "table", "inet", "lldegrade"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return sum(
        int(line.split("packets")[1].split()[0]) for line in out.splitlines() if "packets" in line
    )


@pytest.mark.timeout(300)
def test_zenoh_link_degraded_mid_trajectory_holds_lands_and_keeps_what_arrived(
    sim_factory: Callable[..., SimLinkProcess],
    ground_host: tuple[str, str, str],  # noqa: F811
    tmp_path: Path,
) -> None:
    if shutil.which("nft") is None:
        pytest.skip("needs nft (nftables) for random packet loss")
    namespace, _outside, address = ground_host
    inside = _outside.replace("llva", "llvb")
    events = tmp_path / "plant.jsonl"
    sim = sim_factory("--events", str(events))
    plant = PlantLog(events)
    mission = tmp_path / "long.toml"
    mission.write_text(LONG_MISSION)
    recording = tmp_path / "degraded.rrd"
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
        # About 2 s into the 8 s move. The observer sees modes, not the plan's clock or
        # positions, so the degradation is timed from TRACKING.
        time.sleep(3.5)
        degraded = time.time()
        try:
            _degrade(namespace, inside, LOSS_PCT)
        except subprocess.CalledProcessError as error:
            pytest.skip(f"nftables cannot drop here: {error.stderr.strip()}")

        def story() -> str:
            transitions, _ = observer.snapshot()
            return "\n".join(
                f"{t.unix_s - degraded:+7.2f} s {t.mode} {t.failsafe} {t.reason}"
                for t in transitions
            )

        def first(mode: str) -> float | None:
            transitions, _ = observer.snapshot()
            return next(
                (t.unix_s for t in transitions if t.mode == mode and t.unix_s > degraded), None
            )

        # A stalled session, not a closed one: the hold comes from the heartbeat's silence.
        assert wait_until(lambda: first("HOLD") is not None, 10.0), story()
        hold = first("HOLD")
        assert hold is not None
        transitions, _ = observer.snapshot()
        held = next(t for t in transitions if t.mode == "HOLD" and t.unix_s > degraded)
        assert held.failsafe == "groundstation_lost", held

        # The plant is the witness of the landing: the vehicle's own status shares its Zenoh
        # session with the stalled link, and reached the observer seconds late or not at all.
        def plant_landed_after(t: float) -> float | None:
            plant.read()
            return next(
                (m["unix_s"] for m in plant.modes(1) if m["mode"] == "LAND" and m["unix_s"] > t),
                None,
            )

        assert wait_until(lambda: plant_landed_after(hold) is not None, 30.0), story()
        landing = plant_landed_after(hold)
        assert landing is not None
        transitions, _ = observer.snapshot()
        between = [t for t in transitions if degraded < t.unix_s < landing]
        # Through a link that still passes a packet now and then, the ground station can get a
        # command through (its land, or a hold that ends the failsafe until the vehicle loses
        # it again). Nothing but holding and hovering until the landing, which comes at the
        # latest the vehicle's delay (5 s) after its last failsafe hold.
        assert {t.mode for t in between} <= {"TRACKING", "HOVER", "HOLD", "LANDING"}, story()
        last_hold = max(
            t.unix_s for t in between if t.mode == "HOLD" and t.failsafe == "groundstation_lost"
        )
        assert landing - last_hold <= 5.5, story()

        def settled() -> bool:
            plant.read()
            return plant.settled([1])

        assert wait_until(settled, 60.0), [  # down and disarmed
            (round(m["unix_s"] - degraded, 2), m["mode"], m["armed"], m["landed"])
            for m in plant.modes(1)
        ]
        assert _dropped(namespace) > 0  # the loss really acted on the link
        plant.read()
        times, positions, velocities = plant.poses(1)
        at_degrade = int(np.argmin(np.abs(times - degraded)))
        assert np.linalg.norm(velocities[at_degrade]) > 0.3  # it was moving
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
    record = recording_check(recording, telemetry, None)
    assert record["readable"], record
    written = record["vehicles"]["1"]
    # TCP loses nothing it delivers: every sample between the first and last recorded one is
    # in the file; what never crossed the degraded link is the tail.
    assert written["recorded"] > 200
    assert written["missing_before_last_recorded"] == 0, record
