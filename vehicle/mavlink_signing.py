"""MAVLink 2 signing for the vehicle's autopilot link.

MAVSDK 4.x (the Python binding) has no API for message signing, so the vehicle process puts a
small UDP relay between MAVSDK and the autopilot when a key is configured: it owns the
autopilot's port (``udpin://HOST:PORT``, as MAVSDK would), hands MAVSDK a loopback port
(``udpout://127.0.0.1:P``), signs every frame MAVSDK sends with pymavlink's signing (the
sender's system, component and sequence kept; link id and a timestamp that never falls behind
the wall clock) and passes the autopilot's frames to MAVSDK unchanged (its parser accepts
signed frames). Frames pymavlink's dialect does not know cannot be re-signed (their CRC extra
is unknown); they are dropped and counted, as the autopilot would ignore them unsigned.

Serial autopilot links are not covered: sign there with a MAVLink router that supports
signing, or enable PX4's MAV_SIGN_CFG for the USB exception.
"""

from __future__ import annotations

import contextlib
import logging
import os
import selectors
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

KEY_BYTES = 32
EPOCH_2015_UNIX_S = 1_420_070_400


def load_signing_key(path: Path) -> bytes:
    """A key file holds 64 hex digits (``loadlift certs`` writes them) or 32 raw bytes."""
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise ValueError(f"--mavlink-signing-key {path}: cannot read: {error.strerror}") from None
    try:
        key = bytes.fromhex(data.strip().decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = data
    if len(key) != KEY_BYTES:
        raise ValueError(
            f"--mavlink-signing-key {path}: must hold {KEY_BYTES} bytes (64 hex digits), "
            f"got {len(key)} bytes"
        )
    return key


@dataclass
class SigningStats:
    signed_to_autopilot: int = 0
    to_mavsdk: int = 0
    unsignable_dropped: int = 0
    malformed_dropped: int = 0


class SigningRelay:
    """UDP relay MAVSDK <-> autopilot that signs MAVSDK's frames. ``start()`` / ``close()``."""

    def __init__(self, autopilot_url: str, key: bytes, *, link_id: int = 0) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
        parsed = urlparse(autopilot_url)
        if parsed.scheme not in ("udpin", "udp") or parsed.port is None:
            raise ValueError(
                f"MAVLink signing needs a udpin://HOST:PORT autopilot URL, got {autopilot_url!r} "
                "(for serial links sign in a MAVLink router)"
            )
        self.stats = SigningStats()
        self._autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._mavsdk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._autopilot.bind((parsed.hostname or "0.0.0.0", parsed.port))
            self._mavsdk.bind(("127.0.0.1", 0))
        except OSError as error:
            self.close()
            raise ValueError(
                f"cannot bind {autopilot_url} for the signing relay ({error.strerror})"
            ) from None
        self._autopilot_address: tuple[str, int] | None = None
        self._mavsdk_address: tuple[str, int] | None = None
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._signer = mavlink.MAVLink(None)
        self._signer.signing.secret_key = bytes(key)
        self._signer.signing.sign_outgoing = True
        self._signer.signing.link_id = link_id
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-signing", daemon=True)

    @property
    def mavsdk_url(self) -> str:
        return f"udpout://127.0.0.1:{self._mavsdk.getsockname()[1]}"

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for sock in (self._autopilot, self._mavsdk):
            with contextlib.suppress(OSError):
                sock.close()

    def _run(self) -> None:
        with selectors.DefaultSelector() as selector:
            selector.register(self._autopilot, selectors.EVENT_READ)
            selector.register(self._mavsdk, selectors.EVENT_READ)
            while not self._stop.is_set():
                for key, _ in selector.select(0.2):
                    try:
                        data, address = key.fileobj.recvfrom(65535)  # type: ignore[union-attr]
                    except OSError:
                        continue
                    if key.fileobj is self._autopilot:
                        self._from_autopilot(data, address)
                    else:
                        self._from_mavsdk(data, address)

    def _from_autopilot(self, data: bytes, address: tuple[str, int]) -> None:
        self._autopilot_address = address  # as udpin: answer whoever talks to us
        if self._mavsdk_address is not None:
            with contextlib.suppress(OSError):
                self._mavsdk.sendto(data, self._mavsdk_address)
                self.stats.to_mavsdk += 1

    def _from_mavsdk(self, data: bytes, address: tuple[str, int]) -> None:
        self._mavsdk_address = address
        try:
            messages = self._parser.parse_buffer(data) or []
        except Exception:  # pymavlink can raise on pathological input
            self._parser = mavlink.MAVLink(None)
            self._parser.robust_parsing = True
            self.stats.malformed_dropped += 1
            return
        for message in messages:
            if isinstance(message, mavlink.MAVLink_bad_data):
                self.stats.malformed_dropped += 1
                continue
            if isinstance(message, mavlink.MAVLink_unknown):
                self.stats.unsignable_dropped += 1
                continue
            frame = self._sign(message)
            if self._autopilot_address is not None:
                with contextlib.suppress(OSError):
                    self._autopilot.sendto(frame, self._autopilot_address)
                    self.stats.signed_to_autopilot += 1

    def _sign(self, message: mavlink.MAVLink_message) -> bytes:
        signer = self._signer
        signer.srcSystem = message.get_srcSystem()
        signer.srcComponent = message.get_srcComponent()
        signer.seq = message.get_seq()
        now = int((time.time() - EPOCH_2015_UNIX_S) * 100_000)
        signer.signing.timestamp = max(signer.signing.timestamp, now)
        return bytes(message.pack(signer))
