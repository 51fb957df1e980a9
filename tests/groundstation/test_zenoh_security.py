"""Mutual TLS and access control with the configs ``loadlift certs`` writes: real Zenoh
sessions on loopback (``tls/127.0.0.1``), the vehicle's own ``VehicleBridge`` and the ground
station's ``FleetLink``, each opened from its generated JSON5 file as ``--zenoh-config`` would.

Every attack is paired with a control that shows the same path works for the right identity
(or without access control), so a blocked message means the security, not a dead link.
"""

from __future__ import annotations

import contextlib
import json
import math
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from groundstation.cli import main as loadlift
from groundstation.link import FleetLink, GroundZenohSettings
from groundstation.security import (
    GROUNDSTATION_NAME,
    CertsConfig,
    make_certificate_authority,
    make_leaf_certificate,
    shipped_config_texts,
    vehicle_common_name,
    vehicle_zenoh_config,
    write_certificate,
    write_credentials,
    write_private_key,
)
from tests.helpers import free_tcp_port, latest_telemetry
from vehicle.interface import Command, CommandKind, CommandReply, Keys, Telemetry, VehicleMode
from vehicle.zenoh_bridge import VehicleBridge, ZenohSettings

REPO = Path(__file__).resolve().parents[2]
KEYS = Keys()
# TLS handshakes and declarations on a busy 2-core machine. What these tests check is an
# absence (an intruder receives nothing, reaches nothing), and a declaration the access control
# denies leaves no trace to await: the probes give it this long to take effect.
SETTLE_S = 1.0


def _telemetry(vehicle_id: int, seq: int = 1) -> bytes:
    nan3 = (math.nan, math.nan, math.nan)
    return Telemetry(
        vehicle_id, seq, 1.0, time.time(), (0.0, 0.0, -1.5), (0.0, 0.0, 0.0),
        (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0), nan3, nan3,
        False, VehicleMode.IDLE, 0, False, True, 1.0, 12.0,
    ).encode()  # fmt: skip


@pytest.fixture(scope="module")
def credentials(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("certs")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    written = write_credentials(
        CertsConfig(out, vehicles=2, listen_endpoint=endpoint, connect_endpoint=endpoint)
    )
    written["endpoint"] = endpoint
    return written


def _write(path: Path, config: dict[str, Any]) -> Path:
    path.write_text(json.dumps(config))
    return path


def _session_config(
    tmp_path: Path,
    name: str,
    endpoint: str,
    ca: Path,
    cert_and_key: tuple[Path, Path] | None,
    listen: str | None = None,
) -> zenoh.Config:
    """An intruder's (or a control's) own session: peer, explicit endpoints, no scouting."""
    tls: dict[str, Any] = {"root_ca_certificate": str(ca), "enable_mtls": True}
    if cert_and_key is not None:
        tls["connect_certificate"], tls["connect_private_key"] = map(str, cert_and_key)
        if listen is not None:
            tls["listen_certificate"], tls["listen_private_key"] = map(str, cert_and_key)
    config = {
        "mode": "peer",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": [listen] if listen else []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
    }
    return zenoh.Config.from_file(str(_write(tmp_path / f"{name}.json5", config)))


class Responder:
    """Answers the bridge's command queries the way the vehicle does, and records them."""

    def __init__(self, bridge: VehicleBridge) -> None:
        self.bridge = bridge
        self.payloads: list[bytes] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            for query in self.bridge.poll_commands():
                payload = query.payload.to_bytes() if query.payload is not None else b""
                self.payloads.append(payload)
                try:
                    query.reply(query.key_expr, CommandReply(True, "accepted", "hold").encode())
                except Exception as error:  # reported by the test, not lost in a thread
                    self.errors.append(repr(error))
                finally:
                    query.drop()  # the final reply: the asker's get ends now, not at timeout

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


@contextlib.contextmanager
def fleet(credentials: dict[str, Any]) -> Iterator[tuple[FleetLink, VehicleBridge, Responder]]:
    gs_config = Path(credentials["groundstation"]["zenoh_config"])
    vehicle_config = Path(credentials["vehicles"][0]["zenoh_config"])
    with (
        FleetLink(KEYS, GroundZenohSettings(config_file=gs_config)) as link,
        VehicleBridge(1, KEYS, ZenohSettings(config_file=vehicle_config)) as bridge,
    ):
        responder = Responder(bridge)
        try:
            deadline = time.monotonic() + 10.0
            while 1 not in link.alive_vehicles() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert link.alive_vehicles() == [1], "vehicle 1 never reached the ground station"
            yield link, bridge, responder
        finally:
            responder.close()


def _hold() -> Command:
    return Command(CommandKind.HOLD)


def _probe(
    intruder: zenoh.Session, bridge: VehicleBridge, responder: Responder
) -> tuple[int, int, int]:
    """What an intruding session achieves: (telemetry samples of vehicle 1 it received,
    replies to its command query on vehicle 1, queries that reached vehicle 1)."""
    received: list[bytes] = []
    subscriber = intruder.declare_subscriber(
        KEYS.telemetry(1), lambda sample: received.append(sample.payload.to_bytes())
    )
    time.sleep(SETTLE_S)
    before = len(responder.payloads)
    for seq in range(10):
        bridge.publish_telemetry(_telemetry(1, seq))
        time.sleep(0.02)
    replies = [
        r
        for r in intruder.get(KEYS.command(1), payload=b"intruder", timeout=0.5)
        if r.ok is not None
    ]
    time.sleep(0.2)
    subscriber.undeclare()
    return len(received), len(replies), len(responder.payloads) - before


def test_certs_command_writes_a_valid_chain_and_configs(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    assert loadlift(["certs", "--out", str(tmp_path), "--vehicles", "3", "--json"]) == 0
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    ca_key = ca.public_key()
    assert isinstance(ca_key, ec.EllipticCurvePublicKey), type(ca_key)  # ECDSA, as Zenoh's TLS
    names = {"groundstation": GROUNDSTATION_NAME}
    names.update({f"vehicle{i}": vehicle_common_name(i) for i in (1, 2, 3)})
    for stem, common_name in names.items():
        cert = x509.load_pem_x509_certificate((tmp_path / f"{stem}.pem").read_bytes())
        hash_algorithm = cert.signature_hash_algorithm
        assert hash_algorithm is not None
        ca_key.verify(  # raises if the CA did not sign it
            cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(hash_algorithm)
        )
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == common_name
        assert stat.S_IMODE((tmp_path / f"{stem}.key").stat().st_mode) == 0o600
        zenoh.Config.from_file(str(tmp_path / "zenoh" / f"{stem}.json5"))  # zenoh accepts it
    san = x509.load_pem_x509_certificate((tmp_path / "groundstation.pem").read_bytes())
    hosts = san.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in hosts.get_values_for_type(x509.DNSName)
    signing_key = (tmp_path / "vehicle2.mavlink-key").read_text().strip()
    assert len(bytes.fromhex(signing_key)) == 32
    # No silent overwrite of a fleet's credentials.
    assert loadlift(["certs", "--out", str(tmp_path), "--vehicles", "1"]) == 2


def test_shipped_configs_are_the_generators_output() -> None:
    for name, text in shipped_config_texts().items():
        shipped = REPO / "config" / "zenoh" / name
        assert shipped.read_text() == text, f"{shipped} is stale: regenerate it (docs/security.md)"


def test_session_without_a_valid_certificate_cannot_reach_the_vehicle(
    credentials: dict[str, Any], tmp_path: Path
) -> None:
    endpoint = credentials["endpoint"]
    ca = Path(credentials["ca"])
    # A certificate with the ground station's name, from a CA the fleet does not trust.
    rogue_ca_key, rogue_ca = make_certificate_authority("rogue CA", 1)
    rogue_key, rogue_cert = make_leaf_certificate(
        rogue_ca_key, rogue_ca, GROUNDSTATION_NAME, ["localhost", "127.0.0.1"], 1
    )
    write_certificate(tmp_path / "rogue.pem", rogue_cert)
    write_private_key(tmp_path / "rogue.key", rogue_key)
    with fleet(credentials) as (link, bridge, responder):
        # Control: the real ground station commands the vehicle and gets its telemetry.
        reply = link.send(1, _hold(), timeout_s=5.0)
        assert reply.accepted, (reply.reason, responder.payloads, responder.errors)
        bridge.publish_telemetry(_telemetry(1, 99))
        deadline = time.monotonic() + 3.0
        while link.latest(1) is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert latest_telemetry(link, 1).seq == 99

        intruders = {
            "no client certificate": _session_config(tmp_path, "anon", endpoint, ca, None),
            "certificate of an untrusted CA": _session_config(
                tmp_path, "rogue", endpoint, ca, (tmp_path / "rogue.pem", tmp_path / "rogue.key")
            ),
        }
        for what, config in intruders.items():
            with zenoh.open(config) as intruder:
                assert _probe(intruder, bridge, responder) == (0, 0, 0), what
                assert not list(intruder.info.peers_zid()), f"{what}: a session was established"


def test_vehicle_identity_cannot_command_or_speak_for_another_vehicle(
    credentials: dict[str, Any], tmp_path: Path
) -> None:
    endpoint = credentials["endpoint"]
    ca = Path(credentials["ca"])
    vehicle2 = (
        Path(credentials["out_dir"]) / "vehicle2.pem",
        Path(credentials["out_dir"]) / "vehicle2.key",
    )
    with (
        fleet(credentials) as (link, bridge, responder),
        zenoh.open(_session_config(tmp_path, "v2", endpoint, ca, vehicle2)) as intruder,
    ):
        assert _probe(intruder, bridge, responder) == (0, 0, 0)
        # It may publish its own telemetry (control: the session is up and authorized) ...
        intruder.put(KEYS.telemetry(2), _telemetry(2, 7))
        # ... but not vehicle 1's, on vehicle 1's key or inside its own.
        intruder.put(KEYS.telemetry(1), _telemetry(1, 666))
        intruder.put(KEYS.telemetry(2), _telemetry(1, 667))
        intruder.put(KEYS.status(1), b"forged")
        deadline = time.monotonic() + 3.0
        while link.latest(2) is None and time.monotonic() < deadline:
            time.sleep(0.02)
        # The forged puts went out after the control one: an absence, so they get 0.3 s more
        # to arrive (a later control put would change the sample the test checks).
        time.sleep(0.3)
        assert latest_telemetry(link, 2).seq == 7
        latest1 = link.latest(1)
        assert latest1 is None or latest1.telemetry.seq < 600
        assert link.bad_messages == 1  # the payload that named vehicle 1 on vehicle 2's key
        # Nor may it serve vehicle 1's commands: the ground station reaches the real vehicle.
        impostor = intruder.declare_queryable(KEYS.command(1))
        time.sleep(0.5)  # a denied declaration leaves nothing to await (see SETTLE_S)
        reply = link.send(1, _hold(), timeout_s=5.0)
        assert reply.accepted, (reply.reason, responder.payloads, responder.errors)
        assert impostor.try_recv() is None
        impostor.undeclare()


@pytest.mark.parametrize("access_control", [True, False])
def test_vehicle_accepts_only_the_groundstation_on_a_direct_link(
    credentials: dict[str, Any], tmp_path: Path, access_control: bool
) -> None:
    """A vehicle that an operator gives a listener: its own access control still admits only
    the ground station's certificate (without it, vehicle 2 could command vehicle 1)."""
    out = Path(credentials["out_dir"])
    ca = out / "ca.pem"
    vehicle_endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    config = vehicle_zenoh_config(
        KEYS, ca, out / "vehicle1.pem", out / "vehicle1.key", credentials["endpoint"]
    )
    config["connect"]["endpoints"] = []
    config["listen"] = {"endpoints": [vehicle_endpoint]}
    config["transport"]["link"]["tls"]["listen_certificate"] = str(out / "vehicle1.pem")
    config["transport"]["link"]["tls"]["listen_private_key"] = str(out / "vehicle1.key")
    config["access_control"]["enabled"] = access_control
    path = _write(tmp_path / "vehicle1-listening.json5", config)
    identities = {
        "vehicle 2": (out / "vehicle2.pem", out / "vehicle2.key"),
        "ground station": (out / "groundstation.pem", out / "groundstation.key"),
    }
    reached: dict[str, int] = {}
    with VehicleBridge(1, KEYS, ZenohSettings(config_file=path)) as bridge:
        responder = Responder(bridge)
        try:
            for who, pair in identities.items():
                session_config = _session_config(
                    tmp_path, who.replace(" ", ""), vehicle_endpoint, ca, pair
                )
                # Vehicle 1's certificate names vehicle 1, not 127.0.0.1; the CA still
                # authenticates it.
                session_config.insert_json5("transport/link/tls/verify_name_on_connect", "false")
                with zenoh.open(session_config) as session:
                    reached[who] = _probe(session, bridge, responder)[2]
        finally:
            responder.close()
    assert reached["ground station"] == 1
    assert reached["vehicle 2"] == (0 if access_control else 1)
