"""MAVLink 2 signing (groundstation.wire.signing): the key file, the verifier against the spec and
against pymavlink's signer, sim_link requiring signatures over real UDP, and a signed rehearsal."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation import wire
from groundstation.wire import Result, signing
from sim_link.client import MavClient
from sim_link.config import NoiseConfig, SimConfig
from sim_link.server import SimVehicle

REPO = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def _key_file(tmp_path: Path, data: bytes | str, mode: int = 0o600) -> Path:
    p = tmp_path / "mavlink.key"
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    p.chmod(mode)
    return p


def _signed_packet(key: bytes, link_id: int = 3, ts: int | None = None, sysid: int = 42, seq: int = 0) -> bytes:
    codec = wire.make_codec(sysid, 191)
    signing.enable(codec, key, link_id)
    if ts is not None:
        codec.signing.timestamp = ts
    codec.seq = seq
    return bytes(codec.heartbeat_encode(6, 8, 0, 0, 4, 3).pack(codec))


# ---------------------------------------------------------------------------------------------
def test_key_file_raw_or_hex_and_refused_when_others_can_read_it(tmp_path):
    assert signing.load_key(_key_file(tmp_path, KEY)) == KEY
    assert signing.load_key(_key_file(tmp_path, KEY.hex() + "\n")) == KEY
    for data, mode, words in (
        (KEY, 0o644, "readable by others"),
        (KEY[:16], 0o600, "expected 32 bytes"),
        ("zz" * 32, 0o600, "expected 32 bytes"),
    ):
        with pytest.raises(signing.SigningKeyError, match=words) as e:
            signing.load_key(_key_file(tmp_path, data, mode))
        assert "\n" not in str(e.value)
    with pytest.raises(signing.SigningKeyError, match="no such file"):
        signing.load_key(tmp_path / "absent.key")


def test_signature_is_the_specs_sha256_and_pymavlink_agrees():
    """The signature of pymavlink's signer is SHA-256(key + packet through the timestamp)[:6],
    computed here by hand; the timestamp is 10 us units since 2015 and the link id is carried."""
    ts = signing.timestamp_now(1_766_000_000.0)
    assert ts == (1_766_000_000 - 1_420_070_400) * 100_000
    buf = _signed_packet(KEY, link_id=3, ts=ts)
    assert signing.is_signed(buf) and buf[-13] == 3
    assert int.from_bytes(buf[-12:-6], "little") == ts
    assert buf[-6:] == hashlib.sha256(KEY + buf[:-6]).digest()[:6]
    # pymavlink's receiver with the key accepts what the verifier accepts
    rx = wire.make_codec(1, 1)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = ts
    assert [m.get_type() for m in rx.parse_buffer(buf)] == ["HEARTBEAT"]
    assert signing.Verifier(KEY).check(buf, 42, 191, now_ts=ts) == "signed"


def test_verifier_refuses_wrong_key_replay_stale_and_is_not_poisoned_by_a_forgery():
    now = signing.timestamp_now()
    v = signing.Verifier(KEY)
    a = _signed_packet(KEY, ts=now)
    assert v.check(a, 42, 191, now_ts=now) == "signed"
    assert v.check(a, 42, 191, now_ts=now) == "replayed"  # the same packet again
    assert v.check(_signed_packet(OTHER, ts=now + 10), 42, 191, now_ts=now) == "bad_signature"
    # A forgery far in the future with a wrong key: pymavlink's own check stores its timestamp
    # before comparing the signature, after which the genuine stream is "old". Not here.
    assert v.check(_signed_packet(OTHER, ts=now + 10**9), 42, 191, now_ts=now) == "bad_signature"
    assert v.check(_signed_packet(KEY, ts=now + 20, seq=1), 42, 191, now_ts=now) == "signed"
    # a new stream (another link id) more than a minute behind us
    assert v.check(_signed_packet(KEY, link_id=9, ts=now - 61 * 100_000), 42, 191, now_ts=now) == "stale"
    unsigned = bytes(wire.make_codec(42, 191).heartbeat_encode(6, 8, 0, 0, 4, 3).pack(wire.make_codec(42, 191)))
    assert v.check(unsigned, 42, 191) == "unsigned"
    assert v.counts == {"signed": 2, "replayed": 1, "bad_signature": 2, "stale": 1, "unsigned": 1}


# ---------------------------------------------------------------------------------------------
async def _client(v: SimVehicle, key: bytes | None) -> MavClient:
    c = MavClient(42, 191, target=(v.cfg.sysid, v.cfg.compid), clock=v.clock, sim_speed=v.cfg.speed)
    if key is not None:
        signing.enable(c.codec, key, 0)
    return await c.open(("127.0.0.1", v.port))


async def test_a_vehicle_that_requires_signing_acts_only_on_signed_commands():
    cfg = SimConfig(port=0, speed=2.0, noise=NoiseConfig(enabled=False), ready_time=0.5, signing_key=KEY)
    async with SimVehicle(cfg) as v:
        await asyncio.sleep(0.6)  # ready (simulated 1.2 s)
        for key, verdict in ((None, "signing_unsigned"), (OTHER, "signing_bad_signature")):
            c = await _client(v, key)
            c.heartbeat()
            acks = await c.command(wire.CMD_DO_SET_MODE, [1, 4, 6], timeout=1.0)  # a mode change
            acks += await c.command(400, [1], timeout=1.0)  # arm
            assert acks == [], acks  # refused before it could act: not even an ACK
            assert v.stats().bad.get(verdict, 0) >= 3
            c.close()
        st = v.stats()
        assert st.state_changing_total == 0 and st.arm_events == () and st.signed_accepted == 0
        c = await _client(v, KEY)
        c.heartbeat()
        hb = await c.wait_type("HEARTBEAT", 3.0)
        assert signing.is_signed(hb.get_msgbuf())  # the vehicle signs what it sends
        acks = await c.command(400, [1], timeout=2.0)
        assert [a.result for a in acks] == [Result.ACCEPTED]
        assert v.stats().signed_accepted >= 2 and v.stats().arm_events[-1][1] is True
        # the same signed arm command replayed byte for byte is refused
        n = v.stats().bad.get("signing_replayed", 0)
        c.send_raw(bytes(c.command_long_msg(400, [0]).pack(c.codec)))
        raw = c.command_long_msg(400, [0]).pack(c.codec)
        c.send_raw(raw)
        c.send_raw(raw)
        await asyncio.sleep(0.3)
        assert v.stats().bad.get("signing_replayed", 0) == n + 1
        c.close()


# ---------------------------------------------------------------------------------------------
def test_a_bad_key_file_is_refused_before_anything_starts(tmp_path):
    bad = _key_file(tmp_path, KEY, mode=0o644)
    out = subprocess.run(
        [sys.executable, "-m", "groundstation", "rehearse", "flight_configs/default.yaml", "--signing-key", str(bad)]
        + ["--log-root", str(tmp_path / "logs")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 8, out.stdout + out.stderr
    assert out.stderr.strip().count("\n") == 0 and "readable by others" in out.stderr
    assert "sim_link vehicle pid" not in out.stdout and not (tmp_path / "logs").exists()


@pytest.mark.slow
def test_a_signed_rehearsal_flies_with_every_message_signed_and_checked(tmp_path):
    key = _key_file(tmp_path, os.urandom(32).hex())
    out = subprocess.run(
        [sys.executable, "-m", "groundstation", "rehearse", "flight_configs/default.yaml", "--quiet", "--no-report"]
        + ["--log-root", str(tmp_path / "logs"), "--signing-key", str(key)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    folder = Path(re.search(r"^log folder: (.+)$", out.stdout, re.M).group(1))
    s = json.loads((folder / "summary.json").read_text())
    v = json.loads((folder / "vehicle_stats.json").read_text())
    # the vehicle required signing: it refused nothing, and every message it took was signed (the
    # last few datagrams may be unread when the vehicle is stopped after the flight)
    assert not any(k.startswith("signing_") for k in v["bad"]), v["bad"]
    assert v["signed_accepted"] == v["rx_messages"] and v["rx_datagrams"] == v["rx_messages"]
    assert s["link"]["tx_messages"] - 5 <= v["signed_accepted"] <= s["link"]["tx_messages"]
    assert v["state_changing_total"] > 1000  # the flight's setpoints and commands among them
    # and the ground station checked every vehicle message: all signed with the key
    assert s["link"]["signing"]["rx"] == {"signed": s["link"]["rx_messages"]}
    assert str(key) not in json.dumps(s) and key.read_text() not in (folder / "mission.yaml").read_text()
