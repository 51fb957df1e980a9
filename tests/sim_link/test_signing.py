"""sim_link's signature check against frames pymavlink signs, and the vehicle relay's
re-signing (pure: no sockets)."""

from __future__ import annotations

import os
import secrets
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from sim_link.signing import SignatureCheck, Verdict, load_signing_key, signing_timestamp
from vehicle.mavlink_signing import SigningRelay

pytestmark = pytest.mark.untimed

KEY = secrets.token_bytes(32)


def _signed(key: bytes | None, timestamp: int, link_id: int = 0, system_id: int = 255) -> bytes:
    sender = mavlink.MAVLink(None, system_id, 190)
    if key is not None:
        sender.signing.secret_key = key
        sender.signing.sign_outgoing = True
        sender.signing.link_id = link_id
        sender.signing.timestamp = timestamp
    message = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    return bytes(message.pack(sender))


def test_accepts_signed_and_refuses_unsigned_wrong_key_and_replays() -> None:
    now = time.time()
    ts = signing_timestamp(now)
    check = SignatureCheck(KEY)
    frame = _signed(KEY, ts)
    assert check.check(frame, 76, now) == Verdict.ACCEPTED
    assert check.check(frame, 76, now) == Verdict.REPLAYED  # same timestamp again
    assert check.check(_signed(KEY, ts + 1), 76, now) == Verdict.ACCEPTED
    assert check.check(_signed(None, 0), 76, now) == Verdict.UNSIGNED
    assert check.check(_signed(secrets.token_bytes(32), ts + 2), 76, now) == Verdict.BAD_SIGNATURE
    # A new stream (another link id) more than a minute in the past is a replay.
    stale = signing_timestamp(now - 120.0)
    assert check.check(_signed(KEY, stale, link_id=3), 76, now) == Verdict.REPLAYED
    tampered = bytearray(_signed(KEY, ts + 3))
    tampered[14] ^= 0x01  # one payload bit
    assert check.check(bytes(tampered), 76, now) == Verdict.BAD_SIGNATURE


def test_a_forged_future_timestamp_does_not_lock_out_the_sender() -> None:
    now = time.time()
    ts = signing_timestamp(now)
    check = SignatureCheck(KEY)
    assert check.check(_signed(KEY, ts), 76, now) == Verdict.ACCEPTED
    forged = _signed(secrets.token_bytes(32), ts + 10**9)  # same stream, far future
    assert check.check(forged, 76, now) == Verdict.BAD_SIGNATURE
    assert check.check(_signed(KEY, ts + 1), 76, now) == Verdict.ACCEPTED


def test_radio_status_may_come_unsigned() -> None:
    sender = mavlink.MAVLink(None, 51, 68)
    frame = bytes(mavlink.MAVLink_radio_status_message(200, 190, 80, 60, 50, 0, 0).pack(sender))
    assert SignatureCheck(KEY).check(frame, 109, time.time()) == Verdict.ACCEPTED


def test_relay_re_signs_what_mavsdk_sends_keeping_its_ids() -> None:
    relay = SigningRelay("udpin://127.0.0.1:0", KEY, link_id=2)
    try:
        unsigned = _signed(None, 0, system_id=245)
        message = mavlink.MAVLink(None).parse_buffer(unsigned)[0]
        frame = relay._sign(message)
    finally:
        relay.close()
    assert SignatureCheck(KEY).check(frame, 76, time.time()) == Verdict.ACCEPTED
    decoded = mavlink.MAVLink(None).parse_buffer(frame)[0]
    assert (decoded.get_srcSystem(), decoded.get_srcComponent()) == (245, 190)
    assert decoded.get_seq() == message.get_seq()
    assert frame[-13] == 2  # link id
    assert decoded.command == 400 and decoded.param1 == 1


def test_key_files(tmp_path: Path) -> None:
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    (tmp_path / "raw").write_bytes(KEY)
    (tmp_path / "short").write_text("abcd")
    assert load_signing_key(tmp_path / "hex") == KEY
    assert load_signing_key(tmp_path / "raw") == KEY
    with pytest.raises(ValueError, match="32 bytes"):
        load_signing_key(tmp_path / "short")
    with pytest.raises(ValueError, match="cannot read"):
        load_signing_key(tmp_path / "missing")
