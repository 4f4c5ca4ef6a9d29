"""Both MAVLink receivers against 100,000 hostile packets each: random bytes, truncated and
bit-flipped copies of real traffic, re-framed headers, and valid packets addressed to someone else.

A seeded mutational fuzzer, not a coverage-guided one: every run feeds the same packets (the seed
is printed on failure). The invariant is the issue's: no crash, no hang, and no state change from
a packet that is not valid and addressed to the receiver. Validity is judged per packet by a fresh
pymavlink codec (CRC, length, known id), independently of the receiver under test; the rare
mutant that is valid MAVLink by chance (a re-framed header whose CRC happens to match) is counted
and left out of the invariant.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
from px4capture import tlog_packets

from groundstation import wire
from groundstation.vehicle.link import GCSIdentity, Link
from sim_link.config import NoiseConfig, SimConfig
from sim_link.server import SimVehicle

N_PACKETS = 100_000
SEED = 20261221


def _mutants(templates: list[bytes], n: int, rng: np.random.Generator):
    """n hostile packets from templates: (kind, bytes)."""
    kinds = ("random", "truncated", "bitflip", "length", "spliced")
    known = set(templates)
    for i in range(n):
        kind = kinds[i % len(kinds)]
        t = bytearray(templates[int(rng.integers(len(templates)))])
        if kind == "random":
            b = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
            if rng.random() < 0.5:
                b = b"\xfd" + b[1:]  # a plausible start so the parser goes deeper
        elif kind == "truncated":
            b = bytes(t[: int(rng.integers(1, len(t)))])
        elif kind == "bitflip":
            for _ in range(int(rng.integers(1, 4))):
                t[int(rng.integers(len(t)))] ^= 1 << int(rng.integers(8))
            b = bytes(t)
        elif kind == "length":
            t[1] = (t[1] + int(rng.integers(1, 256))) % 256  # another payload length: framed wrongly
            b = bytes(t)
        else:  # two packets, each cut, joined
            u = templates[int(rng.integers(len(templates)))]
            b = bytes(t[: int(rng.integers(1, len(t)))]) + bytes(u[int(rng.integers(1, len(u))) :])
        if b in known:  # a mutation that undid itself (a bit flipped twice, a splice at the cut)
            b = b[:-1]
        yield kind, b


def _valid_messages(data: bytes) -> list:
    return wire.parse_datagram(wire.make_codec(250, 250), data)


# ---------------------------------------------------------------------------------------------
def test_ground_station_receiver_survives_100k_hostile_packets():
    rng = np.random.default_rng(SEED)
    real = [bytes(p) for p, _ in zip(tlog_packets("main/px4_to_gcs.tlog"), range(3000), strict=False)]
    link = Link("udp://127.0.0.1:0", GCSIdentity(42, 191), target_system=8, target_component=1)
    vehicle = ("127.0.0.1", 14580)
    link._on_datagram(real[0], vehicle, 0.0)  # learn the peer from a genuine packet
    # Valid packets from another system on the same link: a second "vehicle" is never flown.
    other = wire.make_codec(9, 1)
    foreign = [
        bytes(other.heartbeat_encode(2, 12, 157, 393216, 4, 3).pack(other)),
        bytes(
            other.odometry_encode(1, 1, 1, 5, 5, -5, [1, 0, 0, 0], 1, 1, 1, 0, 0, 0, [0] * 21, [0] * 21, 0, 0, 0).pack(
                other
            )
        ),
    ]
    st = link.stats
    accidental, t0 = 0, time.monotonic()
    for i, (kind, data) in enumerate(_mutants(real + foreign, N_PACKETS, rng)):
        before = (st.rx_messages, link.state.odometry, link.state.heartbeat, link.state.armed)
        link._on_datagram(data, vehicle, 1.0 + i * 1e-4)
        msgs = _valid_messages(data)
        if any(m.get_srcSystem() == 8 for m in msgs):
            accidental += 1  # valid MAVLink from the vehicle by chance: it may act
            continue
        after = (st.rx_messages, link.state.odometry, link.state.heartbeat, link.state.armed)
        assert after == before, (SEED, i, kind, data.hex())
    for data in foreign * 50:
        before = (st.rx_messages, link.state.odometry)
        link._on_datagram(data, vehicle, 20.0)
        assert (st.rx_messages, link.state.odometry) == before
    took = time.monotonic() - t0
    assert accidental < N_PACKETS // 1000, accidental
    assert st.rx_other_source >= 100 and link._rx_codec.total_receive_errors >= 0
    print(f"\nground station: {N_PACKETS} hostile packets in {took:.1f} s, {accidental} valid by chance")


# ---------------------------------------------------------------------------------------------
async def test_sim_link_receiver_survives_100k_hostile_packets():
    rng = np.random.default_rng(SEED + 1)
    cfg = SimConfig(port=0, speed=1.0, noise=NoiseConfig(enabled=False), ready_time=0.2)
    async with SimVehicle(cfg) as v:
        await asyncio.sleep(0.5)  # ready: a valid arm command would be accepted now
        c = wire.make_codec(42, 191)
        p = [float("nan")] * 7

        def cmd(target, command, *params):
            args = list(params) + [0.0] * (7 - len(params))
            return bytes(c.command_long_encode(target, 1, command, 0, *args).pack(c))

        mine = [  # what a GCS could do to this vehicle, each valid and addressed to it
            cmd(1, 400, 1),  # arm
            cmd(1, 400, 0, 21196),  # forced disarm
            cmd(1, wire.CMD_DO_SET_MODE, 1, 6, 0),  # OFFBOARD
            cmd(1, 246, 1),  # reboot
            bytes(c.param_set_encode(1, 1, b"COM_OF_LOSS_T", 9.0, 9).pack(c)),
            bytes(c.set_position_target_local_ned_encode(0, 1, 1, 1, 0, 5, 5, -5, 0, 0, 0, 0, 0, 0, 0, 0).pack(c)),
            bytes(c.command_long_encode(1, 1, 511, 0, 31, 1000, *p[:5]).pack(c)),
        ]
        # The same, addressed to another vehicle (sysid 99): valid, and never this vehicle's business.
        theirs = [cmd(99, 400, 1), cmd(99, wire.CMD_DO_SET_MODE, 1, 6, 0), cmd(99, 246, 1)]
        theirs.append(bytes(c.param_set_encode(99, 1, b"COM_OF_LOSS_T", 9.0, 9).pack(c)))
        theirs.append(bytes(c.set_position_target_local_ned_encode(0, 99, 1, 1, 0, 5, 5, -5, *[0] * 8).pack(c)))
        st = v.stats_
        addr = ("127.0.0.1", 40000)
        accidental, t0 = 0, time.monotonic()

        def state():
            return (sum(st.state_changing.values()), v.vehicle.armed, v.vehicle.mode, len(st.params_set))

        for i, (kind, data) in enumerate(_mutants(mine + theirs, N_PACKETS, rng)):
            if kind == "random" and i % 10 == 0:
                data = theirs[i % len(theirs)]  # the misaddressed ones, intact
            before = state()
            v._process(data, addr)
            msgs = _valid_messages(data)
            if any(getattr(m, "target_system", 0) in (0, 1) for m in msgs):
                accidental += 1  # valid and addressed to this vehicle by chance: it may act
                continue
            assert state() == before, (SEED + 1, i, kind, data.hex())
            if i % 2000 == 0:
                await asyncio.sleep(0)  # let the vehicle's own loop run
        took = time.monotonic() - t0
        assert v.error is None and not v._task.done()
        assert st.bad["handler_error"] == 0 and st.bad["wrong_target"] >= 1000
        assert accidental < N_PACKETS // 1000, accidental
        assert accidental > 0 or (not v.vehicle.armed and st.arm_events == [])
        # and it still answers
        before = len(st.arm_events)
        v._process(mine[0], addr)
        assert len(st.arm_events) == before + 1  # a genuine arm command is still obeyed
        print(f"\nsim_link: {N_PACKETS} hostile packets in {took:.1f} s, {accidental} valid by chance")
