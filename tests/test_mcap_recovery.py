"""Crash safety: a child process records a real-time flight; SIGKILL leaves a truncated MCAP that
recover_mcap rewrites up to its last flush, and an .rrd that still reads; SIGTERM and SIGINT close both
files cleanly. Corrupt and missing files give one-line errors."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from groundstation.recording import rrd_file
from groundstation.recording.mcap_file import McapFileError, read_messages, read_summary, recover_mcap
from groundstation.recording.rrd_file import recover_rrd, rrd_column, rrd_rows

TESTS = Path(__file__).resolve().parent
RERUN = str(Path(sys.executable).with_name("rerun"))

CHILD = r"""
import signal, sys, time
sys.path.insert(0, {tests!r})
from test_recorder import feed, px4_flight
from groundstation.recording.recorder import Recorder

# Ctrl-C as a process started from a terminal has it: a test runner started as a background job
# of a non-interactive shell passes SIGINT on ignored, and Python keeps it so (exit 0 after the
# whole flight: seen on fresh-clone runs launched with `&`).
signal.signal(signal.SIGINT, signal.default_int_handler)
if {mode!r} == "term":
    # what the app does: turn SIGTERM into SystemExit so that `with` / atexit close the files
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(143))
flight = px4_flight(8.0)
with Recorder({root!r}, "crash test", mission_yaml="name: crash test\n") as rec:
    print("READY", rec.folder.path, flush=True)
    t0 = rec.t0
    for item in flight.items:
        delay = t0 + item[0] - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        feed(rec, item, t0)
    print("DONE", flush=True)
"""


def _start_child(root: Path, mode: str):
    code = CHILD.format(tests=str(TESTS), mode=mode, root=str(root))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if not line.startswith("READY"):
        proc.kill()
        raise AssertionError(f"child did not start: {line!r} {proc.stderr.read()[-2000:]}")
    return proc, Path(line.split(maxsplit=1)[1].strip())


def _interrupt(root: Path, mode: str, sig: int, after_s: float = 3.0):
    proc, folder = _start_child(root, mode)
    time.sleep(after_s)
    t_signal = time.monotonic()
    proc.send_signal(sig)
    try:
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    # the child's own last words go with its stderr: "DONE" would say it finished before the signal
    return rc, folder, t_signal, proc.stderr.read() + proc.stdout.read()


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    rc, folder, t_kill, _ = _interrupt(tmp_path, "kill", signal.SIGKILL)
    assert rc == -signal.SIGKILL
    src = folder / "flight.mcap"
    assert not (folder / "summary.json").exists()  # nobody got to close()
    with pytest.raises(McapFileError, match="truncated") as info:
        list(read_messages(src))
    assert "\n" not in str(info.value)

    report = recover_mcap(src, tmp_path / "recovered.mcap")
    assert report.truncated and report.messages > 1000 and report.error
    counts, metadata = read_summary(report.dst)  # the standard reader reads the rewritten file
    assert sum(counts.values()) == report.messages
    assert sum(1 for _ in read_messages(report.dst)) == report.messages
    meta = metadata["flight"]
    epoch_ns = int(float(meta["epoch_start"]) * 1e9)
    t0 = float(meta["t0_monotonic"])
    t_last = t0 + (report.last_log_time_ns - epoch_ns) * 1e-9  # on the child's (system) monotonic clock
    assert -0.05 < t_kill - t_last < 1.5, t_kill - t_last
    assert counts["/mavlink/in/ATTITUDE"] > 100 and counts["/setpoint"] > 100

    # the .rrd has no footer but reads, and also reaches the last ~second
    with pytest.warns(Warning, match="no footer"):
        rows = rrd_rows(folder / "flight.rrd")
    assert rows[rrd_file.ENT_SERIES_REF["x"]] > 100 and rows[rrd_file.ENT_VEHICLE] > 30
    with pytest.warns(Warning, match="no footer"):
        t, _ = rrd_column(folder / "flight.rrd", rrd_file.ENT_SERIES_REF["x"])
    assert t_kill - (t0 + t.max()) < 1.5
    # rerun rrd verify rejects the footer-less file; recover_rrd (rerun rrd merge) repairs it
    assert (
        subprocess.run([RERUN, "rrd", "verify", str(folder / "flight.rrd")], capture_output=True, timeout=60).returncode
        == 1
    )
    fixed = recover_rrd(folder / "flight.rrd", tmp_path / "recovered.rrd")
    assert subprocess.run([RERUN, "rrd", "verify", str(fixed)], capture_output=True, timeout=60).returncode == 0
    assert rrd_rows(fixed)[rrd_file.ENT_SERIES_REF["x"]] == rows[rrd_file.ENT_SERIES_REF["x"]]


# SIGTERM: the app's handler raises SystemExit(143); SIGINT: Python's KeyboardInterrupt, which after
# the with-block has closed the files ends the process by SIGINT (Python >= 3.8).
@pytest.mark.parametrize(
    "mode,sig,status,rc_expected", [("term", signal.SIGTERM, 143, 143), ("int", signal.SIGINT, 130, -signal.SIGINT)]
)
def test_sigterm_sigint_close_cleanly(tmp_path, mode, sig, status, rc_expected):
    rc, folder, t_signal, stderr = _interrupt(tmp_path, mode, sig, after_s=2.0)
    assert rc == rc_expected, (rc, stderr[-1000:])
    counts, metadata = read_summary(folder / "flight.mcap")  # no recovery needed
    n = sum(1 for _ in read_messages(folder / "flight.mcap"))
    assert n == sum(counts.values()) and counts["/setpoint"] > 100
    from groundstation.recording.log_folder import read_json

    summary = read_json(folder / "summary.json")
    assert summary["exit_status"] == status
    assert summary["mcap_counts"] == counts
    verify = subprocess.run(
        [RERUN, "rrd", "verify", str(folder / "flight.rrd")], capture_output=True, text=True, timeout=60
    )
    assert verify.returncode == 0, verify.stderr[-500:]
    report = recover_mcap(folder / "flight.mcap", tmp_path / "copy.mcap")
    assert not report.truncated and report.error is None and report.messages == n


def test_corrupt_and_missing_files(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(1).bytes(100_000))
    for call in (
        lambda: list(read_messages(junk)),
        lambda: read_summary(junk),
        lambda: recover_mcap(junk, tmp_path / "out.mcap"),
    ):
        with pytest.raises(McapFileError) as info:
            call()
        msg = str(info.value)
        assert "not an MCAP file" in msg and "\n" not in msg and str(junk) in msg
    missing = tmp_path / "missing.mcap"
    for call in (lambda: list(read_messages(missing)), lambda: recover_mcap(missing, tmp_path / "o.mcap")):
        with pytest.raises(McapFileError) as info:
            call()
        assert "no such file" in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(McapFileError, match="directory"):
        recover_mcap(tmp_path, tmp_path / "o2.mcap")


def test_magic_then_garbage_recovers_nothing(tmp_path):
    from groundstation.recording.mcap_file import MCAP_MAGIC

    f = tmp_path / "cut.mcap"
    f.write_bytes(MCAP_MAGIC + np.random.default_rng(2).bytes(5000))
    report = recover_mcap(f, tmp_path / "out.mcap")
    assert report.truncated and report.messages == 0 and report.error
    counts, _ = read_summary(report.dst)
    assert counts == {}


def test_recovery_does_not_overwrite_its_source(tmp_path):
    from groundstation.recording.mcap_file import MCAP_MAGIC

    f = tmp_path / "a.mcap"
    f.write_bytes(MCAP_MAGIC)
    with pytest.raises(McapFileError, match="new file"):
        recover_mcap(f, f)
