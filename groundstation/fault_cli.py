"""Command-line options of the fault tools, kept free of heavy imports so ``loadlift --help``
stays instant (the tools themselves are ``fault_run`` and ``fault_bench``)."""

from __future__ import annotations

from typing import Any

FAULT_HELP = (
    "inject a fault (repeatable; --autopilot sim_link only). SPEC is "
    "KIND[:KEY=VALUE,...][@t=SECONDS], t counted from "
    "the first arm: link:vehicle=N[,loss=PCT][,latency_ms=MS][,jitter_ms=MS][,duplicate=PCT]"
    "[,corrupt=PCT] | motor:vehicle=N,index=I[,off=0|1] | cog:vehicle=N,x_m=X,y_m=Y,z_m=Z | "
    "gust:vehicle=N,north_n=F,east_n=F,down_n=F[,duration_s=S] | kill:groundstation | "
    "kill:vehicle=N | restart:vehicle=N. Example: --fault link:vehicle=1,loss=20,"
    "latency_ms=50@t=2 --fault kill:groundstation@t=8"
)


def add_fault_argument(parser: Any) -> None:
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC", help=FAULT_HELP)


FAULT_BENCHES = ("fuzz", "soak", "link-faults")


def add_fault_bench_options(benchmark: Any) -> None:
    """The reliability benchmarks; ``benchmark(name, summary)`` returns a new subparser."""
    fuzz = benchmark(
        "fuzz",
        "hypothesis fuzzing of every decoder, the validators and the plant's MAVLink endpoint, "
        "plus hostile commands to a real vehicle process (cases, crashes, "
        "nonfinite_setpoints_sent)",
    )
    fuzz.add_argument(
        "--cases", type=int, default=100_000, help="hypothesis cases (vehicle + plant)"
    )
    fuzz.add_argument(
        "--live-cases",
        type=int,
        default=1000,
        help="hostile command payloads to a real vehicle process over Zenoh",
    )
    soak = benchmark(
        "soak", "N vehicles' telemetry into a recording for --soak-s: lost messages, memory"
    )
    soak.add_argument("--vehicles", type=int, default=4, help="vehicles streaming telemetry")
    soak.add_argument("--soak-s", type=float, default=600.0, help="how long telemetry streams [s]")
    soak.add_argument(
        "--soak-rate-hz", type=float, default=100.0, help="telemetry rate per vehicle"
    )
    faults = benchmark(
        "link-faults",
        "the default mission clean and with --loss/--latency-ms MAVLink faults: residual "
        "swing ratio",
    )
    faults.add_argument("--loss", type=float, default=20.0, help="packet loss [%%]")
    faults.add_argument("--latency-ms", type=float, default=50.0, help="added latency [ms]")
