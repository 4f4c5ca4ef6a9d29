"""sim_link as a separate process: the CLI, the READY line, the JSON stats file across the process
boundary (read-only vs state-changing traffic), the control hook, clean exit on SIGTERM/SIGINT."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from groundstation import wire
from sim_link.client import MavClient

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "sim_link", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_help_and_bad_arguments_get_one_line_errors(tmp_path):
    r = _run("--help")
    assert r.returncode == 0 and "--port" in r.stdout and "--stats-file" in r.stdout
    r = _run("--port", "0", "--speed", "-2")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "speed" in r.stderr
    r = _run("--port", "0", "--config", str(tmp_path / "missing.yaml"))
    assert r.returncode == 2 and "file not found" in r.stderr and r.stderr.count("\n") == 1
    bad = tmp_path / "bad.yaml"
    bad.write_text("faults:\n  loss_rx: 3\n")
    r = _run("--port", "0", "--config", str(bad))
    assert r.returncode == 2 and "loss_rx" in r.stderr and r.stderr.count("\n") == 1
    r = _run("--port", "0", "--param", "NO_SUCH=1")
    assert r.returncode == 2 and "NO_SUCH" in r.stderr
    r = _run()
    assert r.returncode == 2 and "--port" in r.stderr


def _start(tmp_path, *extra):
    stats = tmp_path / "stats.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_link",
            "--port",
            "0",
            "--stats-file",
            str(stats),
            "--control-port",
            "0",
            "--ready-time",
            "1",
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert line.startswith("SIM_LINK_READY "), (line, proc.stderr.read() if proc.poll() is not None else "")
    fields = dict(kv.split("=") for kv in line.split()[1:])
    return proc, stats, int(fields["port"]), int(fields["control_port"]), int(fields["pid"])


async def _wait_stats(path: Path, pred, timeout=5.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            d = json.loads(path.read_text())
            if pred(d):
                return d
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        await asyncio.sleep(0.1)
    raise AssertionError(f"stats file never satisfied the condition: {path.read_text()[:500]}")


async def test_process_stats_file_proves_read_only_traffic_then_rc_switch_and_sigterm(tmp_path):
    proc, stats, port, cport, pid = _start(tmp_path, "--sysid", "3")
    try:
        assert pid == proc.pid
        c = await MavClient(217, 190, target=(3, 1)).open(("127.0.0.1", port))
        for _ in range(3):
            c.heartbeat()
            await asyncio.sleep(0.1)
        hb = await c.wait_type("HEARTBEAT", 5.0)
        assert (hb.get_srcSystem(), hb.type, hb.autopilot) == (3, 2, 12)
        c.send(c.codec.param_request_read_encode(3, 1, b"COM_OF_LOSS_T", -1))
        pv = await c.wait_type("PARAM_VALUE", 2.0)
        assert wire.param_id_str(pv.param_id) == "COM_OF_LOSS_T" and pv.param_value == 1.0
        c.send(c.command_long_msg(512, [148]))
        d = await _wait_stats(stats, lambda d: d["read_only"].get("COMMAND_LONG:512", 0) == 1)
        assert d["read_only"]["HEARTBEAT"] == 3 and d["read_only"]["PARAM_REQUEST_READ"] == 1
        assert d["state_changing_total"] == 0 and d["state_changing"] == {}
        assert d["bad_total"] == 0 and d["tx_messages"] > 50
        # The pilot's RC mode switch through the control hook.
        loop = asyncio.get_running_loop()
        fut = loop.create_future()

        class P(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                fut.set_result(data.decode())

        tr, _ = await loop.create_datagram_endpoint(P, remote_addr=("127.0.0.1", cport))
        tr.sendto(b"rc_mode POSCTL")
        assert await asyncio.wait_for(fut, 2.0) == "ok"
        tr.close()
        hb = await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == wire.PX4Mode.POSCTL.custom_mode)
        c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        d = json.loads(stats.read_text())
        assert d["state_changing"] == {"rc_mode_switch": 1}
        assert d["mode_transitions"][-1]["reason"] == "rc"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


async def test_process_remote_option_and_sigint_exit_zero(tmp_path):
    c = await MavClient(217, 190).open()
    proc, stats, port, cport, pid = _start(tmp_path, "--remote", f"127.0.0.1:{c.port}", "--speed", "2")
    try:
        # Like PX4's onboard link: it streams to the configured remote before anyone talks.
        hb = await c.wait_type("HEARTBEAT", 5.0)
        assert hb.custom_mode == wire.PX4Mode.AUTO_LOITER.custom_mode
        assert len(c.of_type("ATTITUDE")) > 10
        c.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0
        d = json.loads(stats.read_text())
        assert d["rx_datagrams"] == 0 and d["tx_messages"] > 10 and d["sim_time"] > 1.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
