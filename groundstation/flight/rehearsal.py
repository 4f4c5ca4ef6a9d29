"""``rehearse``: fly a mission against sim_link, started as a separate process on ephemeral ports.

The ground station never imports sim_link: it runs ``python -m sim_link`` with ``--port 0`` (the
vehicle binds an ephemeral port) and ``--remote 127.0.0.1:P`` where P is a UDP socket the ground
station has already bound (so there is no port race), reads the ``SIM_LINK_READY port=...`` line,
and then flies exactly as ``fly`` does over ``udp://127.0.0.1:P``. The vehicle runs in its own
session, so a terminal Ctrl-C reaches the ground station only (which then lands the vehicle),
and it is always stopped at the end. Its JSON counters (``--stats-file``) are kept in the flight
folder as ``vehicle_stats.json``, its ground truth (``--truth-log``: the true and the estimated pose,
PX4's local NED, 50 Hz) as ``vehicle_truth.csv``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from groundstation.flight import interrupts
from groundstation.vehicle.link import RCVBUF_BYTES, enable_arrival_stamps

_READY = re.compile(r"SIM_LINK_READY port=(\d+) sysid=(\d+) compid=(\d+)(?: control_port=(\d+))? pid=(\d+)")


def _with_parent_death_signal(cmd: list[str]) -> list[str]:
    """Prefix ``setpriv --pdeathsig TERM`` (util-linux) when available: the vehicle then gets
    SIGTERM when the ground station dies, even by SIGKILL, so no vehicle process is left behind.
    (A ``preexec_fn`` would do the same from Python but forks a multithreaded process.)"""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--pdeathsig", "TERM", *cmd] if setpriv else cmd


class SimLinkError(Exception):
    """sim_link did not start (exit code 5: the vehicle is missing)."""


class SimLinkProcess:
    """One sim_link vehicle process (context manager). ``gcs_sock`` is the bound UDP socket the
    ground station adopts; ``url`` its address; ``rc_mode(MODE)`` a pilot's RC mode switch;
    ``position_reset(dx, dy, dz)`` a jump of the estimate."""

    def __init__(
        self,
        workdir: str | os.PathLike | None = None,
        *,
        sysid: int = 1,
        vehicle_config: str | None = None,
        extra_args=(),
        stats_file: str | None = None,
        ready_timeout_s: float = 120.0,
        remote_port: int | None = None,
        preset: str | None = None,
        policy: str | None = None,
    ):
        self._tmp = None
        if workdir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="sim_link_")
            workdir = self._tmp.name
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.sysid = sysid
        self.vehicle_config = vehicle_config
        self.extra_args = list(extra_args)
        self.stats_file = Path(stats_file) if stats_file else self.workdir / "vehicle_stats.json"
        self.truth_file = self.workdir / "vehicle_truth.csv"
        self.stderr_path = self.workdir / "sim_link.stderr"
        self.ready_timeout_s = ready_timeout_s
        self.remote_port = remote_port  # send to this port instead of a socket of our own
        self.preset = preset  # the vehicle model and onboard policy the mission names
        self.policy = policy
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None
        self.control_port: int | None = None
        self.gcs_sock: socket.socket | None = None
        self.stdout_lines: list[str] = []

    @property
    def url(self) -> str:
        return f"udp://127.0.0.1:{self.gcs_sock.getsockname()[1]}"

    def __enter__(self) -> SimLinkProcess:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        if self.remote_port is None:
            self.gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.gcs_sock.bind(("127.0.0.1", 0))
            # sim_link streams from 0.5 s after boot, while this process may still be starting
            # its recorder: keep those datagrams rather than let the kernel drop them.
            self.gcs_sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            # Stamped on arrival from the start: a datagram that arrives before the option is on
            # is stamped when it is read (Linux), and the ground station reads those after its
            # start-up (26 ODOMETRY of a rehearsal's first second looked 0.06-1.0 s "in transport").
            enable_arrival_stamps(self.gcs_sock)
            gcs_port = self.gcs_sock.getsockname()[1]
        else:
            gcs_port = self.remote_port
        cmd = [
            sys.executable,
            "-m",
            "sim_link",
            "--port",
            "0",
            "--bind",
            "127.0.0.1",
            "--remote",
            f"127.0.0.1:{gcs_port}",
            "--sysid",
            str(self.sysid),
            "--stats-file",
            str(self.stats_file),
            "--truth-log",
            str(self.truth_file),
            "--control-port",
            "0",
        ]
        if self.vehicle_config:
            cmd += ["--config", str(self.vehicle_config)]
        if self.preset:
            cmd += ["--preset", self.preset]
        if self.policy:
            cmd += ["--policy", self.policy]
        cmd = _with_parent_death_signal(cmd + self.extra_args)
        self._stderr = open(self.stderr_path, "wb")
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        try:
            self.proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True, start_new_session=True, env=env
            )
        except OSError as exc:
            self._cleanup_sock()
            raise SimLinkError(f"cannot start sim_link: {exc}") from exc
        line = self._wait_ready()
        m = _READY.search(line)
        self.port = int(m.group(1))
        self.control_port = int(m.group(4)) if m.group(4) else None
        # Keep draining stdout so the child never blocks on a full pipe.
        threading.Thread(target=self._drain, daemon=True, name="sim_link-stdout").start()

    def _wait_ready(self) -> str:
        box: list[str] = []

        def reader():
            for line in self.proc.stdout:
                self.stdout_lines.append(line)
                if _READY.search(line):
                    box.append(line)
                    return

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        t.join(self.ready_timeout_s)
        if not box:
            rc = self.proc.poll()
            self.stop()
            err = (
                self.stderr_path.read_text(errors="replace").strip().splitlines()[-3:]
                if self.stderr_path.exists()
                else []
            )
            raise SimLinkError(
                f"sim_link did not become ready within {self.ready_timeout_s:g} s"
                + (f" (exit {rc})" if rc is not None else "")
                + (": " + " | ".join(err) if err else "")
            )
        return box[0]

    def _drain(self) -> None:
        try:
            for line in self.proc.stdout:
                self.stdout_lines.append(line)
        except (ValueError, OSError):
            pass

    def release_gcs_port(self) -> str:
        """Close our bound socket so that another process (``groundstation fly --url``) can bind
        the port sim_link sends to; returns that URL."""
        url = self.url
        self._cleanup_sock()
        return url

    def rc_mode(self, mode: str, timeout_s: float = 2.0) -> str:
        """A pilot flips the RC mode switch (sim_link's control hook). Returns its reply."""
        return self.control(f"rc_mode {mode}", timeout_s)

    def position_reset(self, dx: float, dy: float, dz: float, timeout_s: float = 2.0) -> str:
        """The vehicle's estimate jumps by (dx, dy, dz) ENU metres now (sim_link's control hook)."""
        return self.control(f"position_reset {dx:g},{dy:g},{dz:g}", timeout_s)

    def control(self, command: str, timeout_s: float = 2.0) -> str:
        """One text command to sim_link's control hook; returns its reply."""
        if self.control_port is None:
            raise SimLinkError("sim_link has no control port")
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.settimeout(timeout_s)
            s.sendto(command.encode(), ("127.0.0.1", self.control_port))
            return s.recv(1024).decode()
        finally:
            s.close()

    def stats(self) -> dict:
        """The latest stats file (sim_link rewrites it every second and at exit)."""
        for _ in range(20):
            try:
                return json.loads(self.stats_file.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                time.sleep(0.05)
        raise SimLinkError(f"no readable stats file at {self.stats_file}")

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (sim_link writes its final stats and exits 0), SIGKILL if it hangs."""
        rc = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                rc = self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                rc = self.proc.wait(5)
        elif self.proc is not None:
            rc = self.proc.returncode
        if getattr(self, "_stderr", None) is not None:
            self._stderr.close()
            self._stderr = None
        self._cleanup_sock()
        return rc

    def _cleanup_sock(self) -> None:
        # The Link adopts the socket and closes it with its transport; closing twice is harmless.
        if self.gcs_sock is not None:
            try:
                self.gcs_sock.close()
            except OSError:
                pass

    def cleanup(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()


def vehicle_summary(stats: dict) -> dict:
    """The few vehicle counters worth a line in the rehearsal summary."""
    return {
        "state_changing": stats.get("state_changing_total"),
        "setpoints_valid": stats.get("setpoints_valid"),
        "failsafes": [f.get("kind") for f in stats.get("failsafes", [])],
        "modes": [t.get("to_mode") for t in stats.get("mode_transitions", [])],
        "armed_events": len(stats.get("arm_events", [])),
    }


def rehearse(
    mission,
    *,
    log_root=None,
    vehicle_config=None,
    sim_args=(),
    stats_file=None,
    quiet=False,
    fly,
    on_started=None,
    signing=None,
    signing_key_file=None,
) -> tuple[int, dict]:
    """Start sim_link, fly ``mission`` against it with ``fly`` (``groundstation.cli._fly``), stop it.

    ``sim_link_dialect: auto`` resolves to ``on`` here: the vehicle is sim_link, started by us.
    ``signing`` (a ``wire.signing.SigningConfig`` loaded from ``signing_key_file``): the ground
    station signs all it sends and the vehicle, given the same file, requires it.
    """
    from groundstation.exit_codes import ExitCode
    from groundstation.flight.runner import FlightOptions
    from groundstation.vehicle.link import GCSIdentity

    # The rehearsal vehicle flies the mission's own vehicle model and onboard policy, so that the
    # log, the analysis and any training samples drawn from it are labelled truthfully.
    sim = SimLinkProcess(
        vehicle_config=vehicle_config,
        extra_args=[*sim_args, *(["--signing-key", str(signing_key_file)] if signing_key_file else [])],
        stats_file=stats_file,
        sysid=mission.link.target_sysid,
        preset=mission.vehicle.preset,
        policy=mission.vehicle.policy,
    )
    try:
        sim.start()
    except SimLinkError as exc:
        print(f"rehearse: {exc}", file=sys.stderr)
        sim.cleanup()
        return ExitCode.VEHICLE_CHECK, {}
    code, summary = ExitCode.INTERNAL, {}
    try:
        if not quiet:
            print(f"sim_link vehicle pid {sim.proc.pid} on 127.0.0.1:{sim.port}; ground station on {sim.url}")
        dialect = "on" if mission.link.sim_link_dialect == "auto" else mission.link.sim_link_dialect
        options = FlightOptions(
            url=sim.url,
            identity=GCSIdentity(mission.link.gcs_sysid, mission.link.gcs_compid),
            target_sysid=mission.link.target_sysid,
            private_dialect=dialect,
            sock=sim.gcs_sock,
            signing=signing,
        )

        async def started(runner):
            runner.sim = sim
            if on_started is not None:
                await on_started(runner)

        code, summary = fly(mission, options, log_root=log_root, quiet=quiet, on_started=started)
    finally:
        with interrupts.deferred("stopping the sim_link vehicle and keeping its files"):
            rc = sim.stop()
            if summary:
                _keep_vehicle_files(sim, summary, rc)
            sim.cleanup()
    return code, summary


def _keep_vehicle_files(sim: SimLinkProcess, summary: dict, rc) -> None:
    """The vehicle's counters and truth into the flight folder, named in the summary."""
    try:
        stats = sim.stats()
        summary["vehicle_stats"] = vehicle_summary(stats)
        dest = Path(summary["log_folder"]) / "vehicle_stats.json"
        shutil.copyfile(sim.stats_file, dest)
        summary["vehicle_stats_file"] = str(dest)
    except Exception as exc:  # the flight result stands; say what is missing
        summary["vehicle_stats"] = {"error": str(exc)}
    try:
        dest = Path(summary["log_folder"]) / "vehicle_truth.csv"
        shutil.copyfile(sim.truth_file, dest)
        summary["vehicle_truth_file"] = str(dest)
    except Exception as exc:
        summary["vehicle_truth_file"] = None
        summary["vehicle_truth_error"] = str(exc)
    summary["vehicle_exit_code"] = rc
