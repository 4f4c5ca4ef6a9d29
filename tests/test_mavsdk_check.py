"""The MAVSDK path (``groundstation check URL --backend mavsdk``) against sim_link run as a separate
process, beside our own check: both see the vehicle ready, and neither changes anything on it."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from groundstation.flight.rehearsal import SimLinkProcess
from groundstation.vehicle.mavsdk_check import mavsdk_url

REPO = Path(__file__).resolve().parents[1]


def test_url_mapping_to_mavsdk():
    assert mavsdk_url("udp://127.0.0.1:14540") == "udpin://127.0.0.1:14540"
    assert mavsdk_url("udpout://10.0.0.2:14550") == "udpout://10.0.0.2:14550"
    assert mavsdk_url("serial:///dev/ttyUSB0?baud=921600") == "serial:///dev/ttyUSB0:921600"


def _check(url: str, backend: str) -> tuple[int, dict]:
    r = subprocess.run(
        [sys.executable, "-m", "groundstation", "check", url, "--backend", backend, "--timeout", "20", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=90,
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, r.stdout + r.stderr
    return r.returncode, json.loads(lines[-1])


def test_mavsdk_and_native_checks_agree_and_change_nothing(tmp_path):
    with SimLinkProcess(tmp_path / "sim", extra_args=["--param", "COM_OBL_RC_ACT=4"]) as sim:
        url = sim.release_gcs_port()
        rc_m, rep_m = _check(url, "mavsdk")
        rc_n, rep_n = _check(url, "native")
        time.sleep(1.2)
        stats = sim.stats()
    assert rc_m == 0 and rep_m["ok"], rep_m
    assert rc_n == 0 and rep_n["ok"], rep_n
    assert rep_m["backend"] == "mavsdk" and rep_n["backend"] == "native"
    # Both read the same (non-default) failsafe parameter from the vehicle.
    assert rep_m["COM_OBL_RC_ACT"] == rep_n["COM_OBL_RC_ACT"] == 4
    assert rep_m["landed_state"] == rep_n["landed_state"] == "ON_GROUND"
    assert rep_m["armed"] is False and rep_n["armed"] is False
    # MAVSDK and we both talked to the vehicle (as two GCS processes in turn), read-only.
    assert stats["read_only"].get("PARAM_REQUEST_READ", 0) >= 6
    assert stats["state_changing_total"] == 0, stats["state_changing"]


def test_mavsdk_check_without_a_vehicle_is_not_ready(tmp_path):
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "check",
            f"udp://127.0.0.1:{port}",
            "--backend",
            "mavsdk",
            "--timeout",
            "2",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 5 and "no autopilot" in r.stdout
