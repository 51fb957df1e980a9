"""Development credentials and secured Zenoh configs: ``loadlift certs``.

Writes a certificate authority, one certificate for the ground station and one per vehicle
(ECDSA P-256, PEM), the Zenoh JSON5 configs that use them (mutual TLS and access control), and
one MAVLink 2 signing key per vehicle-autopilot link. Every process reads its config through
its existing ``--zenoh-config FILE.json5`` option.

Topology of the generated configs: the ground station is a Zenoh peer that listens on TLS;
every vehicle is a peer that only connects to it (it opens no listener and does no scouting,
and a peer never relays between other peers, so a vehicle talks to the ground station only).
Access control runs on both ends, keyed on the certificate common names that mutual TLS
authenticates:

- the ground station accepts from vehicle ``N`` only: telemetry and status puts on
  ``vehicle/N/...``, the command queryable and its replies on ``vehicle/N/command``, the
  liveliness token ``vehicle/N/alive``, and subscriptions (read access) under the fleet
  root. No vehicle may send a query (a command or a trajectory) or publish for another id.
- a vehicle accepts traffic only from the ground station's certificate (this also guards a
  vehicle that an operator gives a listener, e.g. for a mesh).

The development CA's private key is written next to the certificates; for real fleets keep it
offline and sign with your own PKI (the configs only need the paths).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vehicle.interface import Keys

GROUNDSTATION_NAME = "loadlift-groundstation"
DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
MAVLINK_KEY_BYTES = 32
MAX_VEHICLES = 255
REPO_CONFIG_DIR = Path(__file__).resolve().parents[1] / "config" / "zenoh"


def vehicle_common_name(vehicle_id: int) -> str:
    return f"loadlift-vehicle-{vehicle_id}"


@dataclass(frozen=True)
class CertsConfig:
    out_dir: Path
    vehicles: int = 1
    keys: Keys = field(default_factory=Keys)
    listen_endpoint: str = DEFAULT_ENDPOINT
    """Where the ground station listens (``tls/ADDR:PORT``)."""
    connect_endpoint: str = DEFAULT_ENDPOINT
    """Where vehicles connect: the ground station's address as they see it."""
    hosts: Sequence[str] = DEFAULT_HOSTS
    """DNS names and IP addresses in the ground station's certificate: vehicles check the
    host of ``connect_endpoint`` against them."""
    valid_days: int = 365
    force: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.vehicles <= MAX_VEHICLES:
            raise ValueError(f"vehicles must be 1..{MAX_VEHICLES}, got {self.vehicles}")
        if not 1 <= self.valid_days <= 3650:
            raise ValueError(f"valid_days must be 1..3650, got {self.valid_days}")
        for name in ("listen_endpoint", "connect_endpoint"):
            endpoint = getattr(self, name)
            if not endpoint.startswith("tls/"):
                raise ValueError(f"{name} must be a tls/HOST:PORT endpoint, got {endpoint!r}")
        if not self.hosts:
            raise ValueError("hosts must name at least one DNS name or IP address")


# --- certificates --------------------------------------------------------------------------


def _name(common_name: str) -> Any:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "loadlift development"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def write_private_key(path: Path, key: Any) -> None:
    from cryptography.hazmat.primitives import serialization

    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    _write_secret(path, pem)


def _write_secret(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as file:
        file.write(data)
    os.chmod(path, 0o600)


def write_certificate(path: Path, cert: Any) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(hosts: Sequence[str]) -> Any:
    from cryptography import x509

    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def make_certificate_authority(common_name: str, valid_days: int) -> tuple[Any, Any]:
    """A self-signed CA: (private key, certificate)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(_name(common_name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_leaf_certificate(
    ca_key: Any, ca_cert: Any, common_name: str, hosts: Sequence[str], valid_days: int
) -> tuple[Any, Any]:
    """A certificate for TLS client and server use, signed by the CA: (private key, cert).
    Zenoh's access control reads the subject's common name; TLS checks ``hosts`` (SAN)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(_san(hosts), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


# --- Zenoh configs -------------------------------------------------------------------------

ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]
READ_MESSAGES = ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"]


def _tls(
    ca: Path, listen: tuple[Path, Path] | None, connect: tuple[Path, Path] | None
) -> dict[str, Any]:
    tls: dict[str, Any] = {
        "root_ca_certificate": str(ca),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }
    if listen is not None:
        tls["listen_certificate"], tls["listen_private_key"] = str(listen[0]), str(listen[1])
    if connect is not None:
        tls["connect_certificate"], tls["connect_private_key"] = str(connect[0]), str(connect[1])
    return tls


def groundstation_zenoh_config(
    keys: Keys,
    vehicle_ids: Sequence[int],
    ca: Path,
    cert: Path,
    key: Path,
    listen_endpoint: str = DEFAULT_ENDPOINT,
) -> dict[str, Any]:
    """The ground station: a peer listening on TLS, with per-vehicle access control."""
    root = f"{keys.root}/**"
    rules: list[dict[str, Any]] = [
        {
            "id": "to-vehicles",
            "messages": ALL_MESSAGES,
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [root],
        },
        {
            "id": "vehicles-read",
            "messages": READ_MESSAGES,
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [root],
        },
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    all_vehicles = [f"vehicle-{i}" for i in vehicle_ids]
    for vehicle_id in vehicle_ids:
        own = f"vehicle-{vehicle_id}"
        rules += [
            {
                "id": f"{own}-publish",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [keys.telemetry(vehicle_id), keys.status(vehicle_id)],
            },
            {
                "id": f"{own}-serve-commands",
                "messages": ["declare_queryable", "reply"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [keys.command(vehicle_id)],
            },
            {
                "id": f"{own}-presence",
                "messages": ["liveliness_token"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [keys.alive(vehicle_id)],
            },
        ]
        subjects.append({"id": own, "cert_common_names": [vehicle_common_name(vehicle_id)]})
        policies.append(
            {
                "id": f"{own}-own-keys",
                "rules": [f"{own}-publish", f"{own}-serve-commands", f"{own}-presence"],
                "subjects": [own],
            }
        )
    policies.append(
        {
            "id": "every-vehicle",
            "rules": ["to-vehicles", "vehicles-read"],
            "subjects": all_vehicles,
        }
    )
    return {
        "mode": "peer",
        "listen": {"endpoints": [listen_endpoint]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": _tls(ca, (cert, key), (cert, key))}},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }


def vehicle_zenoh_config(
    keys: Keys, ca: Path, cert: Path, key: Path, connect_endpoint: str = DEFAULT_ENDPOINT
) -> dict[str, Any]:
    """A vehicle: a peer that only connects to the ground station and accepts only it."""
    return {
        # A peer that opens no listener: it reaches, and is reached by, the ground station only
        # (a peer does not relay between other peers). It retries until the ground station is up.
        "mode": "peer",
        "connect": {
            "endpoints": [connect_endpoint],
            "retry": {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2},
        },
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": _tls(ca, None, (cert, key))}},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [
                {
                    "id": "groundstation",
                    "messages": ALL_MESSAGES,
                    "flows": ["ingress", "egress"],
                    "permission": "allow",
                    "key_exprs": [f"{keys.root}/**"],
                }
            ],
            "subjects": [{"id": "groundstation", "cert_common_names": [GROUNDSTATION_NAME]}],
            "policies": [{"rules": ["groundstation"], "subjects": ["groundstation"]}],
        },
    }


def _json5_text(header: str, config: dict[str, Any]) -> str:
    # JSON is valid JSON5; the header comment says where the file came from.
    return f"// {header}\n" + json.dumps(config, indent=2) + "\n"


def _write_json5(path: Path, header: str, config: dict[str, Any]) -> None:
    path.write_text(_json5_text(header, config))


SHIPPED_VEHICLES = 4


def shipped_config_texts() -> dict[str, str]:
    """The files in ``config/zenoh/``: the default fleet of 4 vehicles on 127.0.0.1:7447, with
    credential paths relative to the working directory (``certs/``, as written by
    ``loadlift certs --out certs --vehicles 4``). Regenerate with
    ``python -c "from groundstation.security import write_shipped_configs as w; w()"``."""
    keys = Keys()
    certs = Path("certs")
    ca = certs / "ca.pem"
    vehicle_ids = list(range(1, SHIPPED_VEHICLES + 1))
    texts = {
        "groundstation.json5": _json5_text(
            "loadlift ground station: mutual TLS on tls/127.0.0.1:7447 and access control for "
            "vehicles 1..4; paths relative to the working directory (docs/security.md)",
            groundstation_zenoh_config(
                keys, vehicle_ids, ca, certs / "groundstation.pem", certs / "groundstation.key"
            ),
        )
    }
    for vehicle_id in vehicle_ids:
        texts[f"vehicle{vehicle_id}.json5"] = _json5_text(
            f"loadlift vehicle {vehicle_id}: mutual TLS to the ground station, accepts only it; "
            "paths relative to the working directory (docs/security.md)",
            vehicle_zenoh_config(
                keys, ca, certs / f"vehicle{vehicle_id}.pem", certs / f"vehicle{vehicle_id}.key"
            ),
        )
    return texts


def write_shipped_configs(folder: Path = REPO_CONFIG_DIR) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in shipped_config_texts().items():
        (folder / name).write_text(text)


# --- the command ---------------------------------------------------------------------------


def write_credentials(config: CertsConfig) -> dict[str, Any]:
    """Write everything into ``config.out_dir``; return what was written (for ``--json``)."""
    out = config.out_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    if not config.force and (out / "ca.pem").exists():
        raise FileExistsError(
            f"{out / 'ca.pem'} exists; pass --force to replace every credential in {out}"
        )
    ca_key, ca_cert = make_certificate_authority("loadlift development CA", config.valid_days)
    ca_path = out / "ca.pem"
    write_certificate(ca_path, ca_cert)
    write_private_key(out / "ca.key", ca_key)
    (out / "zenoh").mkdir(exist_ok=True)

    gs_key, gs_cert = make_leaf_certificate(
        ca_key, ca_cert, GROUNDSTATION_NAME, list(config.hosts), config.valid_days
    )
    gs_cert_path, gs_key_path = out / "groundstation.pem", out / "groundstation.key"
    write_certificate(gs_cert_path, gs_cert)
    write_private_key(gs_key_path, gs_key)
    vehicle_ids = list(range(1, config.vehicles + 1))
    gs_config_path = out / "zenoh" / "groundstation.json5"
    _write_json5(
        gs_config_path,
        f"loadlift ground station: Zenoh peer, mutual TLS, access control for "
        f"vehicles {vehicle_ids[0]}..{vehicle_ids[-1]} (written by loadlift certs)",
        groundstation_zenoh_config(
            config.keys, vehicle_ids, ca_path, gs_cert_path, gs_key_path, config.listen_endpoint
        ),
    )
    written: dict[str, Any] = {
        "out_dir": str(out),
        "ca": str(ca_path),
        "groundstation": {
            "common_name": GROUNDSTATION_NAME,
            "certificate": str(gs_cert_path),
            "zenoh_config": str(gs_config_path),
        },
        "vehicles": [],
    }
    for vehicle_id in vehicle_ids:
        name = vehicle_common_name(vehicle_id)
        key, cert = make_leaf_certificate(ca_key, ca_cert, name, [name], config.valid_days)
        cert_path, key_path = out / f"vehicle{vehicle_id}.pem", out / f"vehicle{vehicle_id}.key"
        write_certificate(cert_path, cert)
        write_private_key(key_path, key)
        zenoh_path = out / "zenoh" / f"vehicle{vehicle_id}.json5"
        _write_json5(
            zenoh_path,
            f"loadlift vehicle {vehicle_id}: Zenoh peer, mutual TLS to the ground station, "
            "accepts only the ground station (written by loadlift certs)",
            vehicle_zenoh_config(
                config.keys, ca_path, cert_path, key_path, config.connect_endpoint
            ),
        )
        signing_path = out / f"vehicle{vehicle_id}.mavlink-key"
        _write_secret(signing_path, (secrets.token_hex(MAVLINK_KEY_BYTES) + "\n").encode())
        written["vehicles"].append(
            {
                "id": vehicle_id,
                "common_name": name,
                "certificate": str(cert_path),
                "zenoh_config": str(zenoh_path),
                "mavlink_signing_key": str(signing_path),
            }
        )
    return written


def _certs(args: argparse.Namespace) -> int:
    try:
        config = CertsConfig(
            out_dir=args.out,
            vehicles=args.vehicles,
            keys=Keys(args.prefix, args.fleet),
            listen_endpoint=args.listen,
            connect_endpoint=args.connect,
            hosts=tuple(args.host) if args.host else DEFAULT_HOSTS,
            valid_days=args.valid_days,
            force=args.force,
        )
        written = write_credentials(config)
    except (ValueError, FileExistsError, OSError) as error:
        print(f"loadlift certs: error: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(written))
        return 0
    print(f"credentials in {written['out_dir']} (CA: {written['ca']})")
    gs = written["groundstation"]
    print(
        f"  ground station: python -m groundstation run MISSION --zenoh-config {gs['zenoh_config']}"
    )
    for vehicle in written["vehicles"]:
        print(
            f"  vehicle {vehicle['id']}: python -m vehicle --id {vehicle['id']} --zenoh-config "
            f"{vehicle['zenoh_config']} --mavlink-signing-key {vehicle['mavlink_signing_key']}"
        )
    print("  keep ca.key offline for real fleets; *.key files are written mode 0600")
    return 0


def add_certs_parser(commands: Any) -> None:
    certs = commands.add_parser(
        "certs",
        help="write development certificates, secured Zenoh configs and MAVLink signing keys",
        description=(
            "Write a development CA, a certificate for the ground station and one per vehicle, "
            "Zenoh JSON5 configs for mutual TLS and access control (the ground station is the "
            "only one that may send commands; vehicle N may publish only its own "
            "telemetry, status and presence), and one MAVLink 2 signing key per vehicle. Give "
            "each process its config with --zenoh-config (docs/security.md)."
        ),
    )
    certs.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    certs.add_argument("--vehicles", type=int, default=1, help="vehicle ids 1..N")
    certs.add_argument(
        "--listen", default=DEFAULT_ENDPOINT, help="ground station's listen endpoint (tls/...)"
    )
    certs.add_argument(
        "--connect",
        default=DEFAULT_ENDPOINT,
        help="endpoint the vehicles connect to (the ground station's address)",
    )
    certs.add_argument(
        "--host",
        action="append",
        default=None,
        metavar="NAME_OR_IP",
        help="DNS name or IP of the ground station for its certificate (repeatable; "
        "default localhost and 127.0.0.1)",
    )
    certs.add_argument("--prefix", default="loadlift", help="Zenoh key prefix")
    certs.add_argument("--fleet", default="default", help="fleet name in the keys")
    certs.add_argument(
        "--valid-days", type=int, default=365, help="certificate lifetime (CA and leaves)"
    )
    certs.add_argument("--force", action="store_true", help="replace existing credentials")
    certs.add_argument("--json", action="store_true", help="print what was written as JSON")
    certs.set_defaults(handler=_certs)
