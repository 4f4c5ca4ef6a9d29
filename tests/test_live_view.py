"""The live view (``--live``, ``logging.live``): the flight's Rerun recording streamed to a viewer
process on loopback while flight.rrd is written.

The viewer here is a real Rerun process, ``rerun --save FILE``: it receives the stream as a viewer
does (without drawing it) and saves what it received, so that the test can compare it with the
flight's own .rrd, entity by entity. Every port is chosen per test."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from groundstation import wire
from groundstation.exit_codes import ExitCode
from groundstation.flight.mission_config import ConfigError, LiveViewConfig, parse_live_view, parse_mission
from groundstation.recording import live_view, rrd_file
from groundstation.recording.live_view import LiveViewError
from groundstation.recording.recorder import Recorder, RecorderConfig

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "flight_configs" / "default.yaml"


def _wait_port(port: int, proc: subprocess.Popen | None = None, timeout: float = 60.0) -> None:
    if not live_view.wait_listening("127.0.0.1", port, timeout, proc):
        raise AssertionError(f"nothing listens on {port} after {timeout} s (viewer exit code: {proc and proc.poll()})")


class Viewer:
    """``rerun --port PORT --save FILE`` on loopback: a viewer process that keeps what it receives."""

    def __init__(self, tmp: Path, connect: str | None = None):
        self.port = live_view.free_port()
        self.saved = tmp / f"viewer_{self.port}.rrd"
        cmd = [rrd_file.rerun_cli(), "--bind", "127.0.0.1", "--port", str(self.port), "--save", str(self.saved)]
        if connect is not None:
            cmd[1:1] = ["--connect", connect]
        self.log = open(tmp / f"viewer_{self.port}.log", "wb")  # closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)
        if connect is None:
            _wait_port(self.port, self.proc)

    @property
    def url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.port}/proxy"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # the viewer's Ctrl-C: it finishes the file
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


def _feed(rec: Recorder, n: int = 400) -> None:
    """Real records: parsed HEARTBEATs, odometry, setpoints, events (4 s of flight at 100 Hz)."""
    veh, rx = wire.make_codec(1, 1), wire.make_codec(217, 190)
    hb = veh.heartbeat_encode(2, 12, 0x81, wire.PX4Mode.OFFBOARD.custom_mode, 4)
    t = rec.t0
    for k in range(n):
        tk = t + 0.01 * k
        if k % 100 == 0:
            rec.record_mavlink_in(wire.parse_datagram(rx, hb.pack(veh))[0], tk)
            rec.record_event("info", f"step {k}", source="test", t=tk)
        r = np.zeros(14)
        r[0:3] = [np.sin(0.01 * k), np.cos(0.01 * k), 1.5]
        rec.record_setpoint(tk, 0.01 * k, r, seq=k, lateness=0.0)
        if k % 2 == 0:
            rec.record_odometry(tk + 0.004, 0.01 * k, r[0:3] + 0.01, np.zeros(3), 0.1)


def _rows(path: Path) -> dict[str, int]:
    return rrd_file.rrd_rows(path)


# ---------------------------------------------------------------------------------------------
# The target's text: one parser for the mission key and --live
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text,kind,port,url",
    [
        ("spawn", "spawn", 0, None),
        ("serve", "serve", 9876, None),
        ("serve:19999", "serve", 19999, None),
        ("rerun+http://127.0.0.1:9877/proxy", "connect", 9877, "rerun+http://127.0.0.1:9877/proxy"),
        ("rerun://viewer.lan:9000/proxy", "connect", 9000, "rerun://viewer.lan:9000/proxy"),
    ],
)
def test_live_targets_parse(text, kind, port, url):
    live = parse_live_view(text)
    assert (live.kind, live.port, live.url, live.bind) == (kind, port, url, "127.0.0.1")
    assert parse_live_view(live.text) == live  # the canonical text reads back the same
    assert parse_live_view("off") is None


@pytest.mark.parametrize(
    "text,bind,why",
    [
        ("serve:0", "127.0.0.1", "1..65535"),
        ("serve:http", "127.0.0.1", "1..65535"),
        ("http://127.0.0.1:9876/proxy", "127.0.0.1", "expected off, spawn"),
        ("rerun+http://127.0.0.1:9876/", "127.0.0.1", "expected off, spawn"),
        ("rerun+http://127.0.0.1/proxy", "127.0.0.1", "expected off, spawn"),
        ("rerun+http://127.0.0.1:99999/proxy", "127.0.0.1", "expected off, spawn"),
        ("yes", "127.0.0.1", "expected off, spawn"),
        ("serve", "localhost", "not an IP address"),
    ],
)
def test_bad_live_targets_are_refused_with_the_reason(text, bind, why):
    with pytest.raises(ValueError, match=why):
        parse_live_view(text, bind)


def _mission(**logging) -> dict:
    import yaml

    raw = yaml.safe_load(DEFAULT.read_text())
    raw["logging"] = {**raw.get("logging", {}), **logging}
    return raw


def test_the_mission_key_is_checked_on_loading():
    assert parse_mission(_mission(live=False)).logging.live is None  # YAML's bare `off`
    m = parse_mission(_mission(live="serve:19001", live_bind="0.0.0.0"))
    assert (m.logging.live.kind, m.logging.live.port, m.logging.live.bind) == ("serve", 19001, "0.0.0.0")
    # round trip through the resolved mission's YAML (what the flight folder keeps)
    assert parse_mission(m.to_dict()).logging.live == m.logging.live
    for bad, key in (
        ({"live": "serve", "rerun": False}, "logging.live"),
        ({"live": 5}, "logging.live"),
        ({"live": "serve", "live_bind": "everywhere"}, "logging.live_bind"),
    ):
        with pytest.raises(ConfigError) as e:
            parse_mission(_mission(**bad))
        assert key in str(e.value)


# ---------------------------------------------------------------------------------------------
# The recorder's two destinations
# ---------------------------------------------------------------------------------------------
def test_the_viewer_receives_every_row_of_the_file(tmp_path):
    viewer = Viewer(tmp_path)
    try:
        cfg = RecorderConfig(live=LiveViewConfig("connect", viewer.port, viewer.url))
        rec = Recorder(tmp_path / "logs", "live", config=cfg)
        rec.start()
        assert rec.live is not None and viewer.url in rec.live.description
        _feed(rec)
        summary = rec.close()
    finally:
        viewer.stop()
    assert summary["writer_errors"] == 0 and summary["dropped_records"] == 0
    assert summary["live"] == {"target": "connect", "url": viewer.url, "bind": "127.0.0.1", "errors": 0, "lost": None}
    timed = rrd_file.rrd_timeline_rows(rec.folder.rrd)
    assert timed[rrd_file.ENT_TIMING] == 400 and timed[rrd_file.ENT_VEHICLE] == 200
    assert _rows(viewer.saved) == _rows(rec.folder.rrd)  # static rows included
    # the same recording: the viewer's copy carries the file's setpoint series, value for value
    t_f, x_f = rrd_file.rrd_column(rec.folder.rrd, rrd_file.ENT_SERIES_REF["x"])
    t_v, x_v = rrd_file.rrd_column(viewer.saved, rrd_file.ENT_SERIES_REF["x"])
    assert np.array_equal(t_f, t_v) and np.allclose(np.ravel(x_f), np.ravel(x_v))


def test_a_viewer_that_dies_costs_only_the_live_view(tmp_path):
    viewer = Viewer(tmp_path)
    cfg = RecorderConfig(live=LiveViewConfig("connect", viewer.port, viewer.url))
    rec = Recorder(tmp_path / "logs", "live", config=cfg)
    rec.start()
    _feed(rec, 200)
    time.sleep(1.0)  # two live batches reach the viewer
    viewer.proc.kill()
    viewer.proc.wait()
    viewer.log.close()
    t0 = rec.t0
    for k in range(200, 400):  # the flight goes on
        rec.record_setpoint(t0 + 0.01 * k, 0.01 * k, np.zeros(14), seq=k, lateness=0.0)
    t_close = time.monotonic()
    summary = rec.close()
    assert time.monotonic() - t_close < 15.0  # bounded: the live flush gives up, the file does not wait
    assert summary["writer_errors"] == 0 and summary["dropped_records"] == 0
    assert rrd_file.rrd_timeline_rows(rec.folder.rrd)[rrd_file.ENT_TIMING] == 400


def test_a_served_recording_reaches_a_viewer_that_connects_late(tmp_path):
    port = live_view.free_port()
    rec = Recorder(tmp_path / "logs", "live", config=RecorderConfig(live=LiveViewConfig("serve", port)))
    rec.start()
    assert rec.live.url == f"rerun+http://127.0.0.1:{port}/proxy"
    assert f"rerun --connect {rec.live.url}" in rec.live.description
    _feed(rec, 300)
    time.sleep(1.0)
    viewer = Viewer(tmp_path, connect=rec.live.url)  # connects after most of the flight
    try:
        time.sleep(3.0)
        _feed_more = rec.t0
        for k in range(300, 400):
            rec.record_setpoint(_feed_more + 0.01 * k, 0.01 * k, np.zeros(14), seq=k, lateness=0.0)
        summary = rec.close()
        want = _rows(rec.folder.rrd)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (viewer.saved.exists() and _try_rows(viewer.saved) == want):
            time.sleep(0.5)
    finally:
        viewer.stop()
    assert summary["live"]["errors"] == 0
    assert _rows(viewer.saved) == want


def _try_rows(path: Path) -> dict[str, int] | None:
    try:
        return _rows(path)
    except rrd_file.RrdFileError:  # a file still being written may end mid-message
        return None


def test_serving_on_a_taken_port_fails_the_start_and_says_why(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        rec = Recorder(tmp_path / "logs", "live", config=RecorderConfig(live=LiveViewConfig("serve", port)))
        with pytest.raises(LiveViewError, match=f"cannot serve on 127.0.0.1:{port}") as e:
            rec.start()
    assert e.value.exit_code == ExitCode.LIVE_VIEW == 11
    # the folder says why it holds no flight (the log book lists it so)
    summary = json.loads((rec.folder.path / "summary.json").read_text())
    assert summary["exit_status"] == 11 and "cannot serve" in summary["reason"]


# ---------------------------------------------------------------------------------------------
# The commands: refusals reach no vehicle; a rehearsal streams live to a viewer process
# ---------------------------------------------------------------------------------------------
def _rehearse(tmp: Path, *args: str, env=None, timeout=300) -> subprocess.CompletedProcess:
    stats = tmp / "vehicle_stats.json"
    out = subprocess.run(
        [sys.executable, "-m", "groundstation", "rehearse", str(DEFAULT), "--quiet", "--no-report"]
        + ["--log-root", str(tmp / "logs"), "--stats-file", str(stats), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env if env is not None else dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    return out


@pytest.mark.parametrize("case", ["nobody_listens", "no_display"])
def test_a_live_view_that_cannot_be_had_is_refused_before_the_vehicle_hears_anything(tmp_path, case):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if case == "nobody_listens":
        args = ["--live", f"rerun+http://127.0.0.1:{live_view.free_port()}/proxy"]
        why = "no viewer answers at"
    else:
        args = ["--live"]  # spawn, the default
        env.pop("DISPLAY", None)
        env.pop("WAYLAND_DISPLAY", None)
        why = "there is no display"
    out = _rehearse(tmp_path, *args, env=env)
    assert out.returncode == ExitCode.LIVE_VIEW, out.stdout[-2000:] + out.stderr[-2000:]
    lines = [ln for ln in out.stderr.splitlines() if why in ln]
    assert len(lines) == 1 and "nothing was sent to the vehicle" in lines[0], out.stderr
    stats = json.loads((tmp_path / "vehicle_stats.json").read_text())
    assert stats["rx_messages"] == 0 and stats["state_changing_total"] == 0 and stats["arm_events"] == []


def test_a_bad_live_argument_is_a_usage_error(tmp_path):
    out = _rehearse(tmp_path, "--live", "serve:http")
    assert out.returncode == ExitCode.USAGE
    assert out.stderr.strip().splitlines()[-1].startswith("groundstation rehearse: error: --live:")
    assert not (tmp_path / "vehicle_stats.json").exists()  # no vehicle was even started


@pytest.mark.slow
def test_a_rehearsal_streams_live_to_a_viewer_process(tmp_path):
    """The default mission flown with ``--live URL``: the viewer has data while the vehicle flies
    (not only at the end), and holds every row of flight.rrd once the flight is over."""
    viewer = Viewer(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "groundstation", "rehearse", str(DEFAULT), "--quiet", "--no-report"]
        + ["--log-root", str(tmp_path / "logs"), "--live", viewer.url],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    sizes = []
    try:
        while proc.poll() is None:
            sizes.append(viewer.saved.stat().st_size if viewer.saved.exists() else 0)
            time.sleep(0.5)
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        viewer.stop()
    assert proc.returncode == 0, out[-3000:]
    assert f"live view: connect {viewer.url}, 0 errors" in out  # said in the summary, --quiet or not
    folder = Path(next(ln for ln in out.splitlines() if ln.startswith("log folder: ")).split(": ", 1)[1])
    final = viewer.saved.stat().st_size
    # streamed during the flight: half the recording had reached the viewer well before the end
    assert sum(s >= final / 2 for s in sizes) >= 10, (sizes, final)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["live"]["errors"] == 0 and summary["live"]["lost"] is None
    assert summary["dropped_records"] == 0 and summary["writer_errors"] == 0
    rows_v, rows_f = _rows(viewer.saved), _rows(folder / "flight.rrd")
    flown_v, flown_f = rows_v.pop(rrd_file.ENT_FLOWN), rows_f.pop(rrd_file.ENT_FLOWN)
    assert rows_v == rows_f
    # The flown path is one strip per batch: the viewer's every 0.5 s, the file's every 2 s, as
    # without a viewer (its chunks, and so its size, do not grow when live).
    assert flown_f <= summary["duration_s"] / 2.0 + 3 and flown_v >= 2 * flown_f, (flown_v, flown_f)
