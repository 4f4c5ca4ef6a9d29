"""The real-PX4 harness (``make test-px4``): fly the shipped PX4 missions against PX4 v1.16 SITL.

Not part of ``make test`` (CI has no PX4). Needs a PX4 SITL build folder named by the environment
variable PX4_SITL_BUILD (``.../PX4-Autopilot/build/px4_sitl_default``, built as in the README's
"Flying against PX4 SITL"). For each flight: a fresh PX4 working folder (PX4 keeps parameters, and
the ground station pins failsafe parameters, so every flight starts from PX4's defaults), PX4 with
its built-in SIH quadrotor started and waited for ("Ready for takeoff"), ``groundstation fly MISSION
--yes`` over the mission's own link.url, PX4 stopped; PX4's console and its ULog of the flight (SIH's
ground truth is in it) copied into the flight's log folder. A flight passes when the ground station
exits 0 and wrote report.md.

    PX4_SITL_BUILD=/path/to/build/px4_sitl_default python tests/px4_missions.py [--flights N]
        [--mission flight_configs/px4_sitl.yaml ...] [--log-root logs/px4]

PX4's scheduling (``--px4-scheduling``): PX4 SITL asks for SCHED_FIFO for each of its tasks and
gets it when it may (root, or CAP_SYS_NICE); run without that right (a developer's usual account)
it falls back to the normal scheduler. Real-time PX4 threads preempt every normal thread of the
machine, the ground station's streamer at nice -10 included, as a hypervisor's steal would.
``as-launched`` (default) keeps whatever this process may do; ``no-realtime`` drops CAP_SYS_NICE
for PX4 (util-linux ``setpriv``), which is PX4 as a non-root user runs it. Each flight records
how many of PX4's threads ran under which policy.

Prints one line per flight (exit, reason, setpoints skipped, worst lateness, tracking RMS) and a
table per mission; the LAST line is one JSON object with every flight. Exit 0 when every flight
passed, 1 when one failed, 2 when PX4 is not available (the variable unset or no binary there).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from groundstation.flight.cpu_meter import process_cpu_s

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MISSIONS = sorted(str(p.relative_to(REPO)) for p in (REPO / "flight_configs").glob("px4_*.yaml"))
READY = "Ready for takeoff"


def _px4_binary() -> tuple[Path, Path]:
    build = os.environ.get("PX4_SITL_BUILD")
    if not build:
        raise SystemExit(
            "test-px4: PX4_SITL_BUILD is not set: point it at a PX4 v1.16 SITL build folder "
            "(.../build/px4_sitl_default; README: Flying against PX4 SITL)"
        )
    b = Path(build).expanduser().resolve()
    px4 = b / "bin" / "px4"
    if not px4.is_file() or not (b / "etc").is_dir():
        raise SystemExit(f"test-px4: no PX4 SITL build at {b} (need bin/px4 and etc/)")
    return b, px4


SCHEDULING = ("as-launched", "no-realtime")
_NO_REALTIME = ["setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice", "--"]


def _start_px4(build: Path, px4: Path, rundir: Path, instance: int, scheduling: str) -> subprocess.Popen:
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", HEADLESS="1")
    out = open(rundir / "px4_console.log", "wb")  # the child holds it; ours is closed below
    prefix = _NO_REALTIME if scheduling == "no-realtime" else []
    # Its own session: PX4's shell must not see our terminal (stdin from /dev/null) nor our Ctrl-C.
    try:
        return subprocess.Popen(
            [*prefix, str(px4), "-d", str(build / "etc"), "-w", str(rundir), "-i", str(instance)],
            cwd=rundir,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    finally:
        out.close()


def _wait_ready(rundir: Path, proc: subprocess.Popen, timeout_s: float) -> float:
    t0 = time.monotonic()
    log = rundir / "px4_console.log"
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            raise RuntimeError(f"PX4 exited ({proc.returncode}) before {READY!r}")
        if READY in log.read_text(errors="replace"):
            return time.monotonic() - t0
        time.sleep(0.25)
    raise RuntimeError(f"PX4 not {READY!r} within {timeout_s:.0f} s")


def _thread_policies(pid: int) -> dict[str, int]:
    """How many of the process's threads run under each scheduling policy (from /proc)."""
    names = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}
    out: dict[str, int] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            policy = names.get(os.sched_getscheduler(int(tid)), "other_policy")
        except OSError:  # the thread ended meanwhile
            continue
        out[policy] = out.get(policy, 0) + 1
    return out


def _stop_px4(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def _summary(folder: Path | None) -> dict:
    if folder is None:
        return {}
    try:
        return json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


def _analysis(folder: Path) -> dict:
    try:
        return json.loads((folder / "analysis.json").read_text())
    except (OSError, ValueError):
        return {}


def fly_once(
    mission: str,
    build: Path,
    px4: Path,
    log_root: Path,
    instance: int,
    timeout_s: float,
    scheduling: str,
    fly_args: tuple[str, ...] = (),
) -> dict:
    rundir = Path(tempfile.mkdtemp(prefix="px4_run_"))
    proc = _start_px4(build, px4, rundir, instance, scheduling)
    rec: dict = {"mission": mission, "px4_scheduling": scheduling}
    try:
        rec["px4_ready_s"] = round(_wait_ready(rundir, proc, 90.0), 1)
        rec["px4_thread_policies"] = _thread_policies(proc.pid)
        t0, px4_cpu0 = time.monotonic(), process_cpu_s(proc.pid)
        gs = subprocess.run(
            [sys.executable, "-m", "groundstation", "fly", str(REPO / mission), "--yes", "--quiet"]
            + ["--log-root", str(log_root), *fly_args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        rec["duration_s"] = round(time.monotonic() - t0, 1)
        # PX4's CPU over the ground station's whole run (planning, take-off, flight, landing)
        rec["px4_cpu_pct_one_core"] = round(100.0 * (process_cpu_s(proc.pid) - px4_cpu0) / (time.monotonic() - t0), 2)
        rec["exit"] = gs.returncode
        out = gs.stdout + gs.stderr
        m = re.search(r"^log folder: (.+)$", out, re.M)
        folder = Path(m.group(1)) if m else None
        rec["folder"] = str(folder) if folder else None
        (folder or rundir).joinpath("groundstation_console.txt").write_text(out)
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        rec.update(exit=None, reason=f"harness: {exc}")
        folder = None
    finally:
        _stop_px4(proc)
    if folder is not None:
        shutil.copy(rundir / "px4_console.log", folder / "px4_console.log")
        ulogs = sorted(glob.glob(str(rundir / "log" / "*" / "*.ulg")))
        if ulogs:
            shutil.copy(ulogs[-1], folder / "px4.ulg")
        rec["px4_ulog"] = bool(ulogs)
        if ulogs and (folder / "report.md").exists():
            # The report again, now with SIH's ground truth from PX4's ULog beside the estimate.
            subprocess.run(
                [sys.executable, "-m", "groundstation", "analyze", str(folder), "--quiet"],
                cwd=REPO,
                capture_output=True,
                timeout=300,
            )
        rec["report"] = (folder / "report.md").exists()
        an = _analysis(folder)
        fl, tr = an.get("flight") or {}, (an.get("truth") or {}).get("in_flight") or {}
        rec.update(
            takeoff_max_m=((fl.get("by_phase") or {}).get("takeoff") or {}).get("max_position_m"),
            estimate_vs_truth_rms_m=(tr.get("estimate_error") or {}).get("rms_m"),
            truth_vs_reference_rms_m=(tr.get("tracking_truth_vs_reference") or {}).get("rms_m"),
            p99_period_dev_ms=((an.get("setpoint_timing") or {}).get("period_deviation") or {}).get("p99_ms"),
        )
        s = _summary(folder)
        st = s.get("streamer") or {}
        tr = s.get("tracking") or {}
        rec.update(
            reason=s.get("reason", rec.get("reason", "")),
            setpoints=st.get("sent"),
            skipped=st.get("skipped"),
            max_late_ms=st.get("max_late_ms"),
            rate_hz=st.get("rate_hz"),
            tracking_rms_m=tr.get("rms_m"),
            estimator_resets=[r.get("moved") for r in s.get("estimator_resets") or []],
            params_restored=(s.get("params_restored") or {}).get("restored"),
            vehicle_clock_min=(s.get("vehicle_clock") or {}).get("min_rate"),
            gs_cpu_pct=(s.get("cpu") or {}).get("process_pct_one_core"),
            host=(s.get("cpu") or {}).get("host"),
            streamer_run_queue_wait_pct=((s.get("cpu") or {}).get("run_queue_wait_pct") or {}).get("streamer"),
        )
        shutil.rmtree(rundir, ignore_errors=True)
    else:
        rec["px4_rundir"] = str(rundir)  # kept: the console says why
    rec["passed"] = rec.get("exit") == 0 and bool(rec.get("report"))
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", action="append", help="mission YAML (repeatable; default: flight_configs/px4_*.yaml)")
    ap.add_argument("--flights", type=int, default=1, help="consecutive flights per mission (default 1)")
    ap.add_argument("--log-root", default="logs/px4", help="where the flight folders go (default logs/px4)")
    ap.add_argument("--instance", type=int, default=0, help="PX4 instance (its ports: 14540+i; default 0)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds one flight may take (default 300)")
    ap.add_argument(
        "--px4-scheduling",
        choices=SCHEDULING,
        default="as-launched",
        help="as-launched: PX4 takes SCHED_FIFO where it may (root); no-realtime: without CAP_SYS_NICE (default as-launched)",
    )
    a = ap.parse_args(argv)
    try:
        build, px4 = _px4_binary()
    except SystemExit as exc:
        print(exc, file=sys.stderr)
        return 2
    if a.instance != 0:
        print("test-px4: only instance 0 (the missions bind 127.0.0.1:14540)", file=sys.stderr)
        return 2
    missions = a.mission or DEFAULT_MISSIONS
    log_root = (REPO / a.log_root).resolve() if not Path(a.log_root).is_absolute() else Path(a.log_root)
    log_root.mkdir(parents=True, exist_ok=True)
    flights = []
    for mission in missions:
        for i in range(1, a.flights + 1):
            r = fly_once(mission, build, px4, log_root, a.instance, a.timeout, a.px4_scheduling)
            r["n"] = i
            flights.append(r)
            print(
                f"{mission} flight {i}/{a.flights}: {'PASS' if r['passed'] else 'FAIL'} exit {r.get('exit')}"
                f" in {r.get('duration_s')} s; skipped {r.get('skipped')}, worst lateness {r.get('max_late_ms')} ms,"
                f" tracking RMS {r.get('tracking_rms_m')}, take-off max {r.get('takeoff_max_m')} m,"
                f" estimate-truth RMS {r.get('estimate_vs_truth_rms_m')} m, truth-reference RMS"
                f" {r.get('truth_vs_reference_rms_m')} m, p99 period dev {r.get('p99_period_dev_ms')} ms;"
                f" resets {r.get('estimator_resets')};"
                f" PX4 threads {r.get('px4_thread_policies')}, clock min {r.get('vehicle_clock_min')};"
                f" machine {r.get('host')}, streamer waited for a core {r.get('streamer_run_queue_wait_pct')} %"
                + (f"; {r.get('reason')}" if r.get("reason") else ""),
                flush=True,
            )
    print("-" * 72)
    for mission in missions:
        mine = [r for r in flights if r["mission"] == mission]
        ok = sum(r["passed"] for r in mine)
        print(f"{mission}: {ok}/{len(mine)} passed")
        for r in mine:
            if not r["passed"]:
                print(f"  flight {r['n']}: exit {r.get('exit')}: {r.get('reason')} ({r.get('folder')})")
    print(json.dumps({"flights": flights, "passed": sum(r["passed"] for r in flights), "total": len(flights)}))
    return 0 if all(r["passed"] for r in flights) else 1


if __name__ == "__main__":
    sys.exit(main())
