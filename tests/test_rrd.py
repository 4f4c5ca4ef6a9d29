"""flight.rrd of the synthetic 10 s flight, read back with rerun's own readers: ``rr.chunk.RrdReader``
(groundstation.recording.rrd_file helpers) and the ``rerun rrd verify`` / ``rerun rrd stats`` CLI."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_recorder import flown, record_flight, reference

from groundstation.recording import rrd_file
from groundstation.recording.rrd_file import RrdFileError, rrd_column, rrd_rows, rrd_timeline_rows

RERUN = str(Path(sys.executable).with_name("rerun"))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return record_flight(tmp_path_factory.mktemp("logs"))


def _count(flight, kind, mtype=None):
    return sum(1 for _, k, p in flight.items if k == kind and (mtype is None or p.get_type() == mtype))


def test_entities_and_row_counts(recorded):
    flight, rec, summary = recorded
    rows = rrd_timeline_rows(rec.folder.rrd, rrd_file.FLIGHT_TIME)
    n_sp = _count(flight, "setpoint")
    n_odom = _count(flight, "in", "ODOMETRY")
    n_events = flight.counts["/events"]
    expected = {
        **{e: n_sp for e in rrd_file.ENT_SERIES_REF.values()},
        **{e: n_odom for e in rrd_file.ENT_SERIES_ODOM.values()},
        rrd_file.ENT_VEHICLE: n_odom,
        rrd_file.ENT_TIMING: n_sp,
        rrd_file.ENT_TRACK_POS: flight.counts["/tracking/error"],
        rrd_file.ENT_TRACK_YAW: flight.counts["/tracking/error"],
        rrd_file.ENT_EVENTS: n_events,
        rrd_file.ENT_PLAN: 1,
        rrd_file.ENT_WINDOWS: 2,
    }
    for entity, n in expected.items():
        assert rows.get(entity) == n, entity
    assert rows.get(rrd_file.ENT_FLOWN, 0) >= 1
    # the recorder's own bookkeeping agrees with the file
    for entity, n in expected.items():
        assert summary["rrd_rows"][entity] == n, entity
    # static set-up: view coordinates, vehicle axes, series styling
    all_rows = rrd_rows(rec.folder.rrd)
    assert all_rows[rrd_file.ENT_WORLD] == 1
    assert all_rows[rrd_file.ENT_VEHICLE] == n_odom + 1


def test_vehicle_time_timeline(recorded):
    flight, rec, _ = recorded
    rows = rrd_timeline_rows(rec.folder.rrd, rrd_file.VEHICLE_TIME)
    n_odom = _count(flight, "in", "ODOMETRY")
    assert rows[rrd_file.ENT_SERIES_ODOM["x"]] == n_odom and rows[rrd_file.ENT_VEHICLE] == n_odom
    assert rrd_file.ENT_SERIES_REF["x"] not in rows  # setpoints have no vehicle time
    tv, _ = rrd_column(rec.folder.rrd, rrd_file.ENT_SERIES_ODOM["x"], timeline=rrd_file.VEHICLE_TIME)
    t, _ = rrd_column(rec.folder.rrd, rrd_file.ENT_SERIES_ODOM["x"], timeline=rrd_file.FLIGHT_TIME)
    assert np.allclose(tv - t, 12.5, atol=1e-4)  # BOOT_S: the vehicle booted 12.5 s before t0


def test_series_values(recorded):
    _, rec, _ = recorded
    t, v = rrd_column(rec.folder.rrd, rrd_file.ENT_SERIES_REF["x"])
    assert len(t) == 1000 and np.all(np.diff(t) > 0)
    x = np.array([row[0] for row in v])
    assert np.allclose(x, [reference(ti)[0] for ti in t], atol=1e-9)
    t, v = rrd_column(rec.folder.rrd, rrd_file.ENT_SERIES_ODOM["yaw"])
    yaw = np.array([row[0] for row in v])
    assert np.allclose(np.angle(np.exp(1j * (yaw - [flown(ti)[2] for ti in t]))), 0.0, atol=1e-5)
    t, v = rrd_column(rec.folder.rrd, rrd_file.ENT_TRACK_POS)
    e = np.array(v)
    assert e.shape[1] == 4 and np.allclose(e[:, 3], np.linalg.norm(e[:, :3], axis=1))
    lag_err = 2 * math.sin(2 * math.pi / 8 * 0.3 / 2)
    assert np.median(e[:, 3]) == pytest.approx(lag_err, rel=0.05)
    t, v = rrd_column(rec.folder.rrd, rrd_file.ENT_TIMING)
    period = np.array([row[0] if row[0] is not None else np.nan for row in v])
    assert np.nanmedian(period) == pytest.approx(10.0)
    t, v = rrd_column(rec.folder.rrd, rrd_file.ENT_EVENTS, "TextLog:text")
    assert any("odometry gap" in str(x) for x in v)


def test_plan_strips_and_vehicle_pose(recorded):
    _, rec, _ = recorded
    _, strips = rrd_column(rec.folder.rrd, rrd_file.ENT_PLAN, "LineStrips3D:strips")
    pts = np.array(strips[0][0])
    assert pts.shape == (201, 3) and np.allclose(pts[:, 2], 2.0)
    _, strips = rrd_column(rec.folder.rrd, rrd_file.ENT_WINDOWS, "LineStrips3D:strips")
    assert [len(s[0]) for s in strips] == [61, 61]
    t, tr = rrd_column(rec.folder.rrd, rrd_file.ENT_VEHICLE, "Transform3D:translation")
    p, _, _ = flown(t[10])
    assert np.allclose(tr[10], p, atol=1e-4)


def test_blueprint_and_cli(recorded):
    _, rec, _ = recorded
    import rerun.chunk as rrc

    reader = rrc.RrdReader(str(rec.folder.rrd))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    verify = subprocess.run([RERUN, "rrd", "verify", str(rec.folder.rrd)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr[-500:]
    stats = subprocess.run([RERUN, "rrd", "stats", str(rec.folder.rrd)], capture_output=True, text=True, timeout=60)
    assert stats.returncode == 0
    for entity in ("/world/vehicle", "/series/x/reference", "/tracking/position", "/events", "/timing"):
        assert entity in stats.stdout


def test_default_blueprint_views():
    """The 3D view, reference vs odometry for x, y, z and yaw, tracking error, timing and the text log."""
    import rerun.blueprint as rrb

    def views(node):
        if isinstance(node, rrb.View):
            yield node
        else:
            for child in node.contents:
                yield from views(child)

    found = list(views(rrd_file.default_blueprint().root_container))
    kinds = {str(v.origin): type(v).__name__ for v in found}
    assert kinds == {
        "/world": "Spatial3DView",
        "/series/x": "TimeSeriesView",
        "/series/y": "TimeSeriesView",
        "/series/z": "TimeSeriesView",
        "/series/yaw": "TimeSeriesView",
        "/tracking": "TimeSeriesView",
        "/timing": "TimeSeriesView",
        "/events": "TextLogView",
    }


def test_missing_rrd_is_one_line_error(tmp_path):
    with pytest.raises(RrdFileError) as info:
        rrd_rows(tmp_path / "none.rrd")
    assert "no such file" in str(info.value) and "\n" not in str(info.value)
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(RrdFileError) as info:
        rrd_rows(bad)
    assert "\n" not in str(info.value)
