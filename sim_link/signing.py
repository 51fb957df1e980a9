"""MAVLink 2 message signing on sim_link's links, as PX4 does it.

With a 32-byte secret key every incoming frame must carry a valid signature: SHA-256 over the
key, the frame (header, payload, CRC), the link id and the 48-bit timestamp (10 us units since
2015-01-01), truncated to 6 bytes. A timestamp must grow per stream (link id, system,
component), so a replayed frame is refused; a new stream may start at most a minute behind the
local clock. Only RADIO_STATUS may come unsigned (PX4's exception, a radio cannot sign).

The signature is checked before the timestamp is taken as the stream's latest (pymavlink's own
check does it the other way round, so a forged frame with a future timestamp would lock out the
real sender). The key is provisioned at start-up (``--mavlink-signing-key``); a SETUP_SIGNING
message signed with the current key rotates it (an all-zero key turns signing off), as PX4
allows it only over a trusted link.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
from pathlib import Path

KEY_BYTES = 32
SIGNATURE_BLOCK_BYTES = 13  # link id (1) + timestamp (6) + signature (6)
SIGNED_FLAG = 0x01  # MAVLINK_IFLAG_SIGNED in incompat_flags
EPOCH_2015_UNIX_S = 1_420_070_400
NEW_STREAM_WINDOW = 60 * 100_000  # 1 min in 10 us units
UNSIGNED_ALLOWED_MESSAGE_IDS = frozenset({109})  # RADIO_STATUS


def load_signing_key(path: Path) -> bytes:
    """A key file holds 64 hex digits (``loadlift certs`` writes them) or 32 raw bytes."""
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise ValueError(f"--mavlink-signing-key {path}: cannot read: {error.strerror}") from None
    text = data.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = data
    if len(key) != KEY_BYTES:
        raise ValueError(
            f"--mavlink-signing-key {path}: must hold {KEY_BYTES} bytes (64 hex digits), "
            f"got {len(key)} bytes"
        )
    return key


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing time: 10 us units since 2015-01-01 00:00 UTC."""
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * 100_000))


class Verdict(enum.Enum):
    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAYED = "replayed"


class SignatureCheck:
    """Checks incoming frames against one key; keeps the per-stream timestamps."""

    def __init__(self, key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
        self.key = bytes(key)
        self._stream_timestamps: dict[tuple[int, int, int], int] = {}

    def rotate(self, key: bytes) -> None:
        self.key = bytes(key)
        self._stream_timestamps.clear()

    def check(self, frame: bytes, message_id: int, now_unix_s: float) -> Verdict:
        signed = len(frame) > 10 and frame[0] == 0xFD and frame[2] & SIGNED_FLAG
        if not signed:
            if message_id in UNSIGNED_ALLOWED_MESSAGE_IDS:
                return Verdict.ACCEPTED
            return Verdict.UNSIGNED
        if len(frame) < 12 + SIGNATURE_BLOCK_BYTES:
            return Verdict.BAD_SIGNATURE
        expected = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        low, high = struct.unpack("<IH", frame[-12:-6])
        timestamp = low | (high << 32)
        stream = (link_id, frame[5], frame[6])  # link id, system id, component id
        last = self._stream_timestamps.get(stream)
        if last is None:
            if timestamp + NEW_STREAM_WINDOW < signing_timestamp(now_unix_s):
                return Verdict.REPLAYED
        elif timestamp <= last:
            return Verdict.REPLAYED
        self._stream_timestamps[stream] = timestamp
        return Verdict.ACCEPTED
