"""A Zenoh session that will not open is reported in one line that says what to do, without
the Zenoh library's source locations (real sessions on a real TCP port)."""

from __future__ import annotations

import pytest

from groundstation.link import FleetLink, GroundZenohSettings
from tests.helpers import free_tcp_port
from vehicle.interface import Keys, describe_zenoh_open_error


def test_a_second_ground_station_on_a_taken_port_is_told_what_to_do() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with (
        FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,))),
        pytest.raises(RuntimeError) as error,
    ):
        FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,)))
    message = str(error.value)
    assert message.startswith(f"cannot listen on {endpoint}: the address is in use"), message
    assert "--zenoh-listen" in message and "\n" not in message
    assert ".rs:" not in message and "/root/" not in message


def test_other_zenoh_errors_lose_the_library_source_locations() -> None:
    raw = (
        "Invalid endpoint tcp/nowhere: bad address at /home/u/.cargo/git/checkouts/zenoh-1/"
        "io/zenoh-links/src/lib.rs:12. at /home/u/.cargo/zenoh/src/net/runtime/mod.rs:99."
    )
    assert describe_zenoh_open_error(raw, "--zenoh-listen") == (
        "Zenoh session did not open: Invalid endpoint tcp/nowhere: bad address"
    )
