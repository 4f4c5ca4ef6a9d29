"""Hostile and malformed missions flown at a real vehicle: every one is refused with its message and
its documented exit code, and the vehicle's own counters (sim_link's stats file, read before and
after each attempt) prove what reached it: nothing at all for a file refused on loading (exit 3,
8), only read-only traffic for a mission refused after the vehicle check (exit 4, 5)."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from groundstation.flight.rehearsal import SimLinkProcess

REPO = Path(__file__).resolve().parents[1]
DEFAULT = (REPO / "flight_configs" / "default.yaml").read_text()
CKPT = REPO / "planner" / "checkpoints"
pytestmark = pytest.mark.slow


def _edit(**replace: str):
    def make(tmp: Path) -> str:
        text = DEFAULT
        for old, new in replace.items():
            assert old in text, old
            text = text.replace(old, new)
        return text

    return make


def _bomb(tmp: Path) -> str:
    lines = ['a0: &a0 ["x","x","x","x","x","x","x","x","x"]']
    for i in range(1, 9):
        lines.append(f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def _corrupt_checkpoint(tmp: Path) -> str:
    stem = "quadrotor_px4_cascade_px4_sih"
    (tmp / f"{stem}.json").write_bytes((CKPT / f"{stem}.json").read_bytes())
    (tmp / f"{stem}.msgpack").write_bytes((CKPT / f"{stem}.msgpack").read_bytes()[:500])
    return _edit(**{"checkpoint: shipped": f"checkpoint: {tmp / stem}"})(tmp)


# (id, file text or bytes maker, extra CLI args, exit code, words of the message, stage)
# stage "load": refused before the link opens (these run four at a time: none binds the port);
# stage "silent": the link opens, yet the vehicle hears nothing; stage "check": refused after the
# read-only check (the vehicle hears only reads).
CASES = [
    ("wrong_type", _edit(**{"rate_hz: 100": "rate_hz: fast"}), [], 3, "stream.rate_hz", "load"),
    ("nan", _edit(**{"takeoff_height_m: 1.5": "takeoff_height_m: .nan"}), [], 3, "frame.takeoff_height_m", "load"),
    ("infinite", _edit(**{"max_speed_xy_m_s: 3.0": "max_speed_xy_m_s: .inf"}), [], 3, "max_speed_xy_m_s", "load"),
    ("negative_time", _edit(**{"period_s: 3.0": "period_s: -3.0"}), [], 3, "period_s", "load"),
    ("outside_fence", _edit(**{"x_m: 0.4": "x_m: 4.0"}), [], 3, "geofence", "load"),
    ("takeoff_above_fence", _edit(**{"takeoff_height_m: 1.5": "takeoff_height_m: 3.5"}), [], 3, "above", "load"),
    ("huge_file", lambda tmp: DEFAULT + "#" * (2 << 20) + "\n", [], 3, "at most 1048576 bytes", "load"),
    ("yaml_bomb", _bomb, [], 3, "alias", "load"),
    ("duplicate_key", lambda tmp: DEFAULT + "name: again\n", [], 3, "duplicate key", "load"),
    ("not_text", lambda tmp: bytes(range(256)) * 4, [], 3, "cannot read", "load"),
    ("empty", lambda tmp: "", [], 3, "empty", "load"),
    ("a_list", lambda tmp: "- 1\n- 2\n", [], 3, "mapping", "load"),
    ("unknown_key", lambda tmp: DEFAULT + "colour: red\n", [], 3, "colour", "load"),
    (
        "qgc_identity",
        _edit(**{"target_sysid: 1": "target_sysid: 1\n  gcs_sysid: 255"}),
        [],
        3,
        "QGroundControl",
        "load",
    ),
    (
        "heartbeat_timeout_1s",
        _edit(**{"heartbeat_timeout_s: 3.0": "heartbeat_timeout_s: 1.0"}),
        [],
        3,
        "heartbeat",
        "load",
    ),
    (
        "failsafe_needs_rc",
        _edit(**{"offboard_loss_action: land": "offboard_loss_action: position"}),
        [],
        3,
        "needs RC",
        "load",
    ),
    (
        "radio_too_slow",
        _edit(**{"url: udp://127.0.0.1:14640": "url: serial:///dev/ttyUSB0?baud=57600"}),
        [],
        3,
        "100 Hz",
        "load",
    ),
    (
        "checkpoint_of_another_vehicle",
        _edit(
            **{
                "checkpoint: shipped": f"checkpoint: {CKPT / 'quadrotor_se3_hummingbird'}",
            }
        ),
        [],
        3,
        "mismatch on policy",
        "load",
    ),
    ("corrupt_checkpoint", _corrupt_checkpoint, [], 8, "not flax msgpack", "load"),
    (
        "missing_checkpoint",
        _edit(**{"checkpoint: shipped": "checkpoint: /nonexistent/penalty"}),
        [],
        8,
        "not found",
        "load",
    ),
    ("signing_key_wrong_size", lambda tmp: DEFAULT, ["--signing-key", "KEY16"], 8, "32 bytes", "load"),
    ("signing_key_readable", lambda tmp: DEFAULT, ["--signing-key", "KEY644"], 8, "chmod 600", "load"),
    ("signing_key_missing", lambda tmp: DEFAULT, ["--signing-key", "/nonexistent/key"], 8, "key", "load"),
    # refused after the check: the vehicle heard reads only
    ("too_fast_for_px4", _edit(), [], 4, "exceeds the limit 0.5 m/s", "check"),
    # a vehicle of another identity: not even a parameter read is sent to it
    ("another_vehicle", _edit(**{"target_sysid: 1": "target_sysid: 7"}), [], 5, "heard only system 1", "silent"),
]


def _fly(path: Path, url: str | None, extra: list[str], cwd: Path) -> tuple[int, str]:
    args = [sys.executable, "-m", "groundstation", "fly", str(path), "--yes", *extra]
    if url is not None:
        args += ["--url", url]
    out = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=120)
    return out.returncode, out.stdout + out.stderr


def _counts(sim) -> tuple[int, int]:
    time.sleep(1.2)  # sim_link rewrites its stats every second
    st = sim.stats()
    return st["rx_messages"], st["state_changing_total"]


def test_hostile_missions_are_refused_and_reach_nothing(tmp_path):
    for name, size, mode in (("KEY16", 16, 0o600), ("KEY644", 32, 0o644)):
        (tmp_path / name).write_bytes(b"0" * size)
        (tmp_path / name).chmod(mode)
    unreachable: dict = {}

    def fly_unreachable():
        # A link nobody answers on: exit 5 after the 20 s connect timeout, nothing else.
        p = tmp_path / "unreachable.yaml"
        p.write_text(DEFAULT)
        unreachable["result"] = _fly(p, "udp://127.0.0.1:9", [], tmp_path)

    side = threading.Thread(target=fly_unreachable)
    side.start()
    # PX4's own horizontal speed limit below the plan's peak (1.23 m/s): the one mission that
    # passes loading is refused by the planner after the read-only check.
    with SimLinkProcess(tmp_path / "sim", extra_args=["--param", "MPC_XY_VEL_MAX=0.5"]) as sim:
        url = sim.release_gcs_port()
        rx0, sc0 = _counts(sim)
        seen, wrong = [], []

        def attempt(case):
            name, make, extra, code, words, stage = case
            body = make(tmp_path)
            path = tmp_path / f"{name}.yaml"
            (path.write_bytes if isinstance(body, bytes) else path.write_text)(body)
            rc, out = _fly(path, url, extra, tmp_path)
            if rc != code:
                return f"{name}: exit {rc}, want {code}: {out[-600:]}", rc
            if words not in out or "Traceback" in out:  # one line says why, never a traceback
                return f"{name}: {words!r} not in: {out[-600:]}", rc
            return None, rc

        loading = [c for c in CASES if c[5] == "load"]
        with ThreadPoolExecutor(4) as pool:
            results = list(pool.map(attempt, loading))
        rx1, sc1 = _counts(sim)
        wrong += [w for w, _ in results if w]
        seen += [(c[0], rc, "-", "-") for c, (_, rc) in zip(loading, results, strict=True)]
        if (rx1, sc1) != (rx0, sc0):
            wrong.append(f"{len(loading)} files refused on loading, yet the vehicle heard {rx1 - rx0} messages")
        rx0, sc0 = rx1, sc1
        for case in [c for c in CASES if c[5] != "load"]:
            w, rc = attempt(case)
            rx1, sc1 = _counts(sim)
            seen.append((case[0], rc, rx1 - rx0, sc1 - sc0))
            wrong += [w] if w else []
            if sc1 != sc0:
                wrong.append(f"{case[0]}: {sc1 - sc0} state-changing messages reached the vehicle")
            if case[5] == "silent" and rx1 != rx0:
                wrong.append(f"{case[0]}: the vehicle heard {rx1 - rx0} messages")
            if case[5] == "check" and rx1 == rx0:
                wrong.append(f"{case[0]}: refused after the check, yet it never talked to the vehicle")
            rx0, sc0 = rx1, sc1
        stats = sim.stats()
    assert not wrong, "\n".join(wrong)
    assert stats["arm_events"] == [] and stats["params_set"] == [] and stats["state_changing_total"] == 0
    side.join(60)
    rc, out = unreachable["result"]
    assert rc == 5 and re.search(r"no heartbeat from the vehicle within 20 s", out), out
    print("\n".join(f"{n:32s} exit {rc}  vehicle heard {rx} (state-changing {sc})" for n, rc, rx, sc in seen))
