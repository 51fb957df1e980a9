"""``loadlift bench hil``: real PX4 SITL instances on sim_link's plant over PX4's simulator
interface, in lockstep. For each fleet size: the real-time factor achieved (simulated seconds
per wall second, at most 1), the HIL_SENSOR rate each PX4 gets, and the lockstep round trip
(sensor sample out to PX4's motor outputs back).

The plant runs in this process (``sim_link.hil.HilWorld`` on a thread), PX4 in its own
processes; the vehicles stand disarmed on the ground, where PX4 runs its estimator and every
control loop as in flight.
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from groundstation import px4_sitl
from sim_link.hil import HilConfig, HilWorld
from sim_link.mavlink_endpoint import Home
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird
from sim_link.px4_airframe import parameter_environment


def _one_fleet(px4_dir: Path, vehicles: int, duration_s: float, logs: Path) -> dict[str, Any]:
    with px4_sitl.reserve_instances(vehicles) as slots:
        return _one_fleet_in(px4_dir, slots.base, vehicles, duration_s, logs)


def _one_fleet_in(
    px4_dir: Path, base: int, vehicles: int, duration_s: float, logs: Path
) -> dict[str, Any]:
    config = HilConfig(
        vehicles=vehicles,
        hil_port_base=px4_sitl.SIMULATOR_PORT_BASE + base,
        system_id_base=base + 1,
        load_port_base=px4_sitl.OFFBOARD_PORT_BASE + base,
    )
    parameters = {
        k.removeprefix("PX4_PARAM_"): v
        for k, v in parameter_environment(hummingbird, REFERENCE_SLUNG_LOAD).items()
    }
    stop = threading.Event()
    instances: list[px4_sitl.Px4Instance] = []
    with HilWorld(config) as world:
        thread = threading.Thread(target=world.run, args=(stop,), name="hil-world", daemon=True)
        thread.start()
        try:
            booted = time.monotonic()
            for i in range(vehicles):
                instances.append(
                    px4_sitl.start_instance(
                        px4_dir,
                        base + i,
                        logs / f"px4-{vehicles}-{i}",
                        px4_sitl.MODEL_HIL,
                        parameters,
                    )
                )
            px4_sitl.wait_ready(instances, 120.0)
            boot_s = time.monotonic() - booted
            home = Home()
            for instance in instances:
                px4_sitl.set_global_origin(
                    instance.instance, home.latitude_deg, home.longitude_deg, home.altitude_m
                )
            sim_start, wall_start = world.t_s, time.monotonic()
            sensors_start = [i.stats.sensor_messages for i in world.instances]
            timeouts_start = [i.stats.lockstep_timeouts for i in world.instances]
            for plant in world.instances:
                plant.round_trips_s.clear()
            time.sleep(duration_s)
            wall = time.monotonic() - wall_start
            simulated = world.t_s - sim_start
            rates = [
                (i.stats.sensor_messages - s0) / wall
                for i, s0 in zip(world.instances, sensors_start, strict=True)
            ]
            trips = np.array([t for i in world.instances for t in i.round_trips_s]) * 1e3
            timeouts = sum(
                i.stats.lockstep_timeouts - t0
                for i, t0 in zip(world.instances, timeouts_start, strict=True)
            )
        finally:
            for instance in instances:
                instance.stop()
            stop.set()
            thread.join(timeout=10.0)
    return {
        "px4_instances": vehicles,
        "real_time_factor": round(simulated / wall, 3),
        "sensor_rate_hz_per_instance": round(float(np.mean(rates)), 1),
        "sensor_rate_hz_nominal": round(1.0 / config.sensor_period_s, 1),
        "lockstep_round_trip_ms_p50": round(float(np.percentile(trips, 50)), 3)
        if trips.size
        else None,
        "lockstep_round_trip_ms_p99": round(float(np.percentile(trips, 99)), 3)
        if trips.size
        else None,
        "lockstep_timeouts": timeouts,
        "boot_to_ready_s": round(boot_s, 1),
        "measured_wall_s": round(wall, 2),
    }


def bench_hil(
    vehicle_counts: Sequence[int],
    duration_s: float,
    px4_dir: Path | None,
    report: Path | None = None,
) -> dict[str, Any]:
    """One run per fleet size; raises ``px4_sitl.Px4Error`` when PX4 is missing or stalls."""
    directory = px4_sitl.find_px4_dir(px4_dir)
    logs = Path(tempfile.mkdtemp(prefix="loadlift-bench-hil-"))
    runs = [_one_fleet(directory, n, duration_s, logs) for n in vehicle_counts]
    out = {"benchmark": "hil", "duration_s": duration_s, "logs": str(logs), "runs": runs}
    if report is not None:
        from groundstation.bench_report import table, write_report

        keys = [k for k in runs[0] if k != "measured_wall_s"]
        write_report(
            report,
            "Real PX4 in lockstep on sim_link's plant",
            f"`loadlift bench hil --px4-instances {','.join(map(str, vehicle_counts))} "
            f"--duration-s {duration_s:g}`: PX4 SITL instances standing disarmed on the plant "
            "(estimator and every control loop running), each over its own HIL link.",
            [("Runs", table(keys, [[run[k] for k in keys] for run in runs]))],
        )
        out["report"] = str(report)
    return out
