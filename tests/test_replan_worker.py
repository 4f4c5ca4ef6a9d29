"""The planning process (groundstation.flight.replan_worker) and the CPU meter, for real: a
spawned child that builds the shipped PX4 penalty's planner, answers, dies, raises in its solve
(the fault matrix's planner_raise drill), or cannot start; and per-thread CPU read from the
kernel's accounting."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from groundstation.flight import planning as mp
from groundstation.flight.cpu_meter import CpuMeter
from groundstation.flight.live_plan import LivePlan, ReplanConfig
from groundstation.flight.mission_config import load_mission
from groundstation.flight.replan_worker import (
    DRILL_RAISE_MESSAGE,
    ReplanWorker,
    SolveRequest,
    WorkerCallFailed,
    WorkerDied,
    WorkerInit,
)
from groundstation.flight.replanner import FlightReplanner
from groundstation.flight.streamer import raise_process_priority, raise_thread_priority
from planner import compile_cache

REPO = Path(__file__).resolve().parents[1]
LONG = REPO / "flight_configs" / "long_figure.yaml"


def _mission(tmp_path: Path, **edits):
    raw = yaml.safe_load(LONG.read_text())
    raw["trajectory"]["lissajous"]["windows"] = 2
    for key, value in edits.items():
        node = raw
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return load_mission(path)


def test_a_planning_process_that_cannot_build_its_planner_says_why(tmp_path):
    m = _mission(tmp_path)
    # the checkpoint is checked when the child builds its planner: point it at nothing
    broken = dataclasses.replace(m, penalty=dataclasses.replace(m.penalty, shipped=False, checkpoint=tmp_path / "none"))
    w = ReplanWorker(WorkerInit(broken, mp.mission_limits(m), 0.0, ReplanConfig()))
    w.start()
    with pytest.raises(WorkerDied, match="could not start: .*none"):
        w.wait_ready(120)
    w.close()
    assert w.join(10) is not None


def test_a_planning_process_killed_mid_solve_fails_the_call_and_later_calls(tmp_path):
    m = _mission(tmp_path)
    plan, _ = mp.plan_mission(m)
    frame = mp.mission_frame(m, np.zeros(3), 0.0)
    w = ReplanWorker(WorkerInit(m, mp.mission_limits(m), plan.segment("mission[0]").t0, ReplanConfig()))
    w.start()
    info = w.wait_ready(120)
    assert info["pid"] == w.pid != os.getpid() and info["nice"] >= 10
    t_k = plan.segment("mission[0]").t0
    req = SolveRequest(0, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), t_k - 1.5, t_k, plan, frame)
    fut = w.call("solve", req)
    os.kill(w.pid, signal.SIGKILL)
    with pytest.raises(WorkerDied, match=r"ended \(exit -9\)"):
        fut.result(timeout=30)
    with pytest.raises(WorkerDied):
        w.call("solve", req).result(timeout=5)
    w.close()


@pytest.fixture(scope="module")
def two_windows(tmp_path_factory):
    """The 2-window long figure, planned, and its frame at the origin."""
    m = _mission(tmp_path_factory.mktemp("m"))
    plan, _ = mp.plan_mission(m)
    return m, plan, mp.mission_frame(m, np.zeros(3), 0.0)


def _on_plan(plan, frame, t: float) -> SimpleNamespace:
    """An odometry sample exactly on the plan at plan time t (local ENU, level, at rest in rate)."""
    ref = frame.reference_to_local(plan.setpoint(t))
    yaw = float(ref[12])
    q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    return SimpleNamespace(p=ref[:3], v=ref[3:6], q=q, w=np.zeros(3), t_recv=time.monotonic())


def _request(k, plan, frame) -> SolveRequest:
    t_k = plan.segment(f"mission[{k}]").t0
    o = _on_plan(plan, frame, t_k - 1.5)
    return SolveRequest(k, o.p, o.v, o.q, o.w, t_k - 1.5, t_k, plan, frame)


def test_a_solve_that_raises_fails_that_call_alone_and_the_next_window_is_solved(two_windows):
    """The planner_raise drill: the child's solve raises; that call fails with the exception's
    type and message (WorkerCallFailed), the same process lives on and solves the next window
    (its chain of windows intact: the result splices onto the pre-planned window before it)."""
    m, plan, frame = two_windows
    cache = compile_cache.enabled()
    init = WorkerInit(
        m,
        mp.mission_limits(m),
        plan.segment("mission[0]").t0,
        ReplanConfig(),
        compile_cache=str(cache) if cache is not None else None,
    )
    w = ReplanWorker(init)
    w.start()
    try:
        pid = w.wait_ready(120)["pid"]
        assert w.call("drill_raise", DRILL_RAISE_MESSAGE).result(timeout=30) == "armed"
        with pytest.raises(WorkerCallFailed, match=r"^PlannerDrillError: drill planner_raise: .* \(mission\[0\]\)$"):
            w.call("solve", _request(0, plan, frame)).result(timeout=120)
        res = w.call("solve", _request(1, plan, frame)).result(timeout=120)  # armed once: solved
        assert res.segment.name == "mission[1]" and res.reason is None, res.reason
        assert w.pid == pid and w._proc.is_alive()
    finally:
        w.close()
        w.join(10)


def test_the_flight_keeps_the_window_whose_solve_raised_and_replans_the_next(two_windows):
    """FlightReplanner with the drill armed: window 0's solve raises in the planning process, so
    window 0 stays the pre-planned one (no swap), said once ("failed (PlannerDrillError: ...)");
    window 1 is re-solved by the same process and spliced after it."""
    m, plan, frame = two_windows
    t_k = [plan.segment(f"mission[{k}]").t0 for k in range(2)]
    cfg = ReplanConfig(lead_s=2.9)  # a long wait for the answer: a busy machine is not "late"
    clock = {"t": t_k[0] - cfg.lead_s}
    notes: list[str] = []
    cache = compile_cache.enabled()
    live = LivePlan(plan)
    rp = FlightReplanner(
        m,
        live,
        frame=frame,
        limits=mp.mission_limits(m),
        t_plan_fn=lambda: clock["t"],
        odometry_fn=lambda: _on_plan(plan, frame, clock["t"]),
        notify=notes.append,
        config=cfg,
        compile_cache=str(cache) if cache is not None else None,
    )

    def outcomes(n: int) -> list:
        t_end = time.monotonic() + 60
        while len(rp.outcomes) < n and time.monotonic() < t_end:
            time.sleep(0.02)
        return list(rp.outcomes)

    try:
        rp.warmup()
        rp.drill_planner_raise()
        rp.tick()  # window 0 submitted, after the drill was armed
        (o0,) = outcomes(1)
        assert o0.k == 0 and not o0.spliced, o0
        assert o0.reason.startswith(f"failed (PlannerDrillError: {DRILL_RAISE_MESSAGE} (mission[0]))"), o0.reason
        assert live.plan is plan and live.swaps == 0  # nothing of the failed window reached the plan
        clock["t"] = t_k[1] - cfg.lead_s
        rp.tick()
        _, o1 = outcomes(2)
        assert o1.k == 1 and o1.spliced, o1
        assert live.swaps == 1 and live.plan.segment("mission[0]") is plan.segment("mission[0]")
        failed = [n for n in notes if "mission[0]" in n]
        assert failed == [f"replan mission[0] {o0.reason}: kept the pre-planned window"], notes
        assert any(n.startswith("drill planner_raise: the planning process will raise") for n in notes), notes
        assert rp.summary()["kept"] == {"0": o0.reason} and rp.summary()["spliced"] == [1]
    finally:
        rp.close()
        rp.worker.join(10)


def test_cpu_meter_charges_each_thread_and_the_planning_process_with_what_they_used():
    """The meter's shares against each one's own clock over the same span: the spinning thread's
    CLOCK_THREAD_CPUTIME_ID, the spinning process's rusage. How much CPU a busy machine leaves
    them does not matter; that the meter charges each with what it got does."""
    hog = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nprint(time.process_time(), flush=True)\n"
            "t = time.monotonic()\nwhile time.monotonic() - t < 30: pass",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    hog_cpu0 = float(hog.stdout.readline())  # its start-up, before the span
    meter = CpuMeter()
    stop = threading.Event()
    spun = [0.0]

    def spin():
        while not stop.is_set():
            spun[0] = time.thread_time()

    t = threading.Thread(target=spin, name="setpoint-streamer-test")
    meter.start(planner_pid=hog.pid)
    t.start()
    time.sleep(1.0)
    before = spun[0]
    t_report = time.monotonic()
    rep = meter.report("test", planner_pid=hog.pid)  # while the thread runs: a thread that ended
    after = spun[0]
    hog.kill()
    elapsed = time.monotonic() - t_report
    _, _, usage = os.wait4(hog.pid, 0)
    hog.returncode = -9
    stop.set()  # is in the process total only (ended_threads_pct)
    t.join()
    hog_cpu = usage.ru_utime + usage.ru_stime - hog_cpu0
    wall = rep["wall_s"]
    by = rep["by_thread_pct"]
    # /proc counts whole clock ticks (10 ms): over a 1 s span a share is good to 2 % of a core.
    # The thread's own clock was read just before and just after the meter's reading; the
    # process's rusage after the kill, at most `elapsed` of CPU later than the meter's reading.
    tick = 2.5
    assert 100.0 * before / wall - tick <= by["streamer"] <= 100.0 * after / wall + tick, (rep, before, after)
    assert after > 0.0
    hog_pct = rep["planner_process_pct"]
    assert 100.0 * (hog_cpu - elapsed) / wall - tick <= hog_pct <= 100.0 * hog_cpu / wall + tick, (rep, hog_cpu)
    assert by.get("event_loop_and_link", 0.0) < 20, rep  # the main thread slept
    assert rep["total_pct_one_core"] >= rep["process_pct_one_core"] + rep["planner_process_pct"] - 1
    assert "CPU: ground station" in CpuMeter.line(rep)
    # The machine: what this process and the hog used is part of what all the cores did (steal is
    # time a vCPU wanted to run and its host did not let it).
    host = rep["host"]
    used = (by["streamer"] + rep["planner_process_pct"]) / host["cores"]
    assert host["busy_pct_of_all_cores"] + host["steal_pct_of_all_cores"] >= 0.8 * used, rep
    assert 0.0 <= host["steal_pct_of_all_cores"] <= 100.0 and "hypervisor" in CpuMeter.line(rep)
    assert set(rep["run_queue_wait_pct"]) >= {"streamer", "event_loop_and_link"}, rep


def test_cpu_meter_adds_the_sender_process():
    meter = CpuMeter()
    meter.start(sender_cpu_s=2.0)
    time.sleep(0.2)
    rep = meter.report("test", sender_cpu_s=2.05)
    assert abs(rep["sender_process_pct"] - 100.0 * 0.05 / rep["wall_s"]) < 0.5
    assert rep["total_pct_one_core"] >= rep["process_pct_one_core"] + rep["sender_process_pct"] - 0.1
    assert "setpoint sender process" in CpuMeter.line(rep)


def test_streamer_priority_is_raised_or_the_reason_is_given(monkeypatch):
    got = []
    t = threading.Thread(target=lambda: got.append(raise_thread_priority(-10)))
    t.start()
    t.join()
    # root (or CAP_SYS_NICE): raised; otherwise the summary says what it needs
    assert got[0] == "nice -10" or "needs CAP_SYS_NICE" in got[0], got
    assert raise_thread_priority(None) == "unchanged (not asked)"

    def refuse(*_):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "setpriority", refuse)
    assert "nice -10 needs CAP_SYS_NICE" in raise_thread_priority(-10)


def test_sender_process_priority_is_real_time_or_the_reason_is_given(monkeypatch):
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        got = raise_process_priority(child.pid, -10, 10)
        # root (or CAP_SYS_NICE): SCHED_FIFO, as the kernel reports it; otherwise why not
        if got.startswith("SCHED_FIFO"):
            assert got == "SCHED_FIFO 10"
            assert os.sched_getscheduler(child.pid) == os.SCHED_FIFO
            assert os.sched_getparam(child.pid).sched_priority == 10
        else:
            assert "needs CAP_SYS_NICE" in got, got

        def refuse(*_):
            raise PermissionError(13, "Permission denied")

        # SCHED_FIFO refused: the nice is tried, and the summary says what was done
        monkeypatch.setattr(os, "sched_setscheduler", refuse)
        other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
        try:
            got = raise_process_priority(other.pid, -10, 10)
            assert got == "nice -10" or "needs CAP_SYS_NICE" in got, got
            assert os.sched_getscheduler(other.pid) == os.SCHED_OTHER
        finally:
            other.kill()
            other.wait()
        assert raise_process_priority(child.pid, None, None) == "priority unchanged (not asked)"
    finally:
        child.kill()
        child.wait()
