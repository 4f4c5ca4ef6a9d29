"""The vehicle's clock rate against the ground station's (PX4 SITL is not lockstep)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from groundstation.vehicle.clock_rate import ClockRateMeter

REPO = Path(__file__).resolve().parents[1]


def test_rate_over_a_window_with_jitter_and_a_clock_reset():
    rng = np.random.default_rng(0)
    m = ClockRateMeter(window_s=5.0)
    for k in range(400):  # 30 Hz for 13 s, vehicle at 0.62 x, 0-4 ms of transport jitter
        t = k / 30.0
        m.add(t + rng.uniform(0.0, 0.004), 100.0 + 0.62 * t)
        if t < 4.9:
            assert m.rate() is None  # not a full window yet
    r = m.rate()
    assert r.rate == pytest.approx(0.62, abs=0.002) and r.window_s >= 5.0
    assert m.min_rate == pytest.approx(0.62, abs=0.002)
    m.add(20.0, 1.0)  # the vehicle rebooted: its clock went back
    assert m.rate() is None


def test_a_backlog_read_late_does_not_move_the_rate():
    """The ground station's loop stalled for 0.9 s at the window's start and then read the backlog in
    one burst: the receive times are late, the vehicle's clock is not. Taking the window's end points
    at face value reads 0.7 x as 0.83 x (what a starved CI run printed: 0.86)."""
    rng = np.random.default_rng(1)
    m = ClockRateMeter(window_s=5.0)
    naive = []
    for k in range(300):  # 30 Hz for 10 s, vehicle at 0.70 x
        t = k / 30.0
        t_recv = t + rng.uniform(0.0, 0.003)
        if 5.0 <= t < 5.9:
            t_recv = 5.9 + rng.uniform(0.0, 0.003)  # the stall: all read at 5.9 s
        m.add(t_recv, 0.70 * t)
        naive.append((t_recv, 0.70 * t))
    # End points at face value: the first sample read in the burst (vehicle 5.0 s, read at 5.9 s)
    # against the last one.
    first = naive[150]
    assert (naive[-1][1] - first[1]) / (naive[-1][0] - first[0]) > 0.83  # fooled
    r = m.rate()
    assert r.rate == pytest.approx(0.70, abs=0.003)
    assert m.min_rate == pytest.approx(0.70, abs=0.003)
    assert (naive[-1][1] - first[1]) / (naive[-1][0] - first[0]) > 0.75  # the end points are fooled


def test_a_duplicate_vehicle_time_is_ignored():
    m = ClockRateMeter(window_s=1.0)
    for k in range(40):
        m.add(k / 20.0, 0.5 * k / 20.0)
        m.add(k / 20.0 + 0.001, 0.5 * k / 20.0)  # the same ODOMETRY again
    assert m.rate().rate == pytest.approx(0.5, abs=1e-3)


@pytest.mark.slow
def test_a_vehicle_at_0_7_x_real_time_is_said(tmp_path):
    """sim_link at speed 0.7 is what PX4 SITL does on a busy machine: the flight says so."""
    out = subprocess.run(
        [sys.executable, "-m", "groundstation", "rehearse", "flight_configs/default.yaml", "--no-report"]
        + ["--log-root", str(tmp_path), "--sim-arg=--speed=0.7"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=400,
    )
    text = out.stdout + out.stderr
    m = re.search(r"vehicle clock runs at (\d\.\d\d) x the ground station's", text)
    assert m, text[-3000:]
    assert 0.6 <= float(m.group(1)) <= 0.75
