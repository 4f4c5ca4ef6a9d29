"""The command line: subcommands, one-line errors with exit code 2, exit codes 3/4 for bad or
infeasible missions, hooks for the other commands, and --help for every subcommand."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from groundstation.cli import SUBCOMMANDS, main

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "flight_configs" / "default.yaml"


def _one_line(text: str) -> bool:
    return len(text.strip().splitlines()) == 1 and "Traceback" not in text


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["bogus"],
        ["plan"],
        ["fly", str(DEFAULT), "--url", "udp://127.0.0.1"],  # no port
        ["fly", str(DEFAULT), "--url", "tcp://1.2.3.4:5"],
        ["fly", str(DEFAULT), "--arm-at-boot-s", "nan"],
        ["fly", str(DEFAULT), "--arm-at-boot-s", "-3"],
        ["fly", str(DEFAULT), "--arm-at-boot-s", "soon"],
        ["check", "udp://127.0.0.1"],
        ["check", "udp://127.0.0.1:0", "--timeout", "-1"],
        ["check", "udp://127.0.0.1:0", "--backend", "grpc"],
        ["rehearse", str(DEFAULT), "--no-such-flag"],
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert _one_line(err), err


def test_help_for_every_subcommand(capsys):
    for cmd in ("plan", "rehearse", "fly", "check", "kill", *SUBCOMMANDS):
        assert main([cmd, "--help"]) == 0
        out = capsys.readouterr().out
        assert "usage: groundstation " + cmd in out
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "Exit codes" in out and "rehearse" in out


@pytest.mark.parametrize("cmd", ["analyze", "review"])
def test_folder_commands_refuse_a_missing_folder_with_exit_8(cmd, tmp_path, capsys):
    assert main([cmd, str(tmp_path / "no_such_flight")]) == 8
    assert _one_line(capsys.readouterr().err)


def test_plan_prints_summary_and_feasibility(capsys):
    assert main(["plan", str(DEFAULT)]) == 0
    out = capsys.readouterr().out
    assert "takeoff" in out and "mission[0]" in out and "land" in out and "feasibility" in out


def test_plan_invalid_mission_exit_3(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(DEFAULT.read_text().replace("takeoff_height_m: 1.5", "takeoff_height_m: -1"))
    assert main(["plan", str(bad)]) == 3
    err = capsys.readouterr().err
    assert _one_line(err) and "takeoff_height_m" in err
    assert main(["plan", str(tmp_path / "missing.yaml")]) == 3


def test_plan_infeasible_mission_exit_4(tmp_path, capsys):
    slow = tmp_path / "slow.yaml"
    slow.write_text(DEFAULT.read_text().replace("max_speed_xy_m_s: 3.0", "max_speed_xy_m_s: 0.5"))
    assert main(["plan", str(slow)]) == 4
    err = capsys.readouterr().err
    # The default plans dynamics-aware: one progress line (planning takes seconds), then the
    # refusal on one line of its own.
    *progress, last = err.strip().splitlines()
    assert [line for line in progress if not line.startswith("planning ")] == [], err
    assert _one_line(last) and "plan infeasible" in last, err


def test_kill_needs_the_typed_word_and_sends_nothing_otherwise(capsys):
    assert main(["kill", "udp://127.0.0.1:0", "--confirm", "yes"]) == 2
    assert "nothing sent" in capsys.readouterr().err


def test_console_script_entry_point():
    exe = Path(sys.executable).with_name("groundstation")
    r = subprocess.run([str(exe), "plan", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "usage: groundstation plan" in r.stdout


def test_a_link_that_listens_beyond_loopback_is_said():
    from groundstation.cli import _exposed_bind

    assert _exposed_bind("udp://127.0.0.1:14540") is None and _exposed_bind("udp://localhost:14540") is None
    assert _exposed_bind("udpout://10.0.0.2:14550") is None  # sends to a known address
    assert "every interface" in _exposed_bind("udp://:14540")
    assert "192.168.1.5" in _exposed_bind("udpin://192.168.1.5:14540")
