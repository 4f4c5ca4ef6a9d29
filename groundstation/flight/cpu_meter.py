"""What the ground station costs the laptop in flight: its CPU per thread and its planning
process's, over a span of the flight, as percent of one core and CPU seconds per flight minute.

Read from Linux's per-thread accounting (``/proc/self/task/<tid>/stat``: utime + stime, in
clock ticks of 1/SC_CLK_TCK s, usually 10 ms): a thread's CPU is what the kernel charged it, so
the streamer's share is the streamer's, not an estimate. Python threads are named by their
``threading`` name (matched on ``native_id``); native threads (XLA's, Rerun's, the MAVLink
library's) by the kernel's thread name. Threads that ended inside the span are in the process
total but in no thread's share (``ended_threads_pct``). Where there is no /proc (not Linux),
the report says so instead of inventing figures: only the process total is given.

The machine around it, over the same span: ``host`` from /proc/stat, the share of all its cores
that was busy and the share its hypervisor took (steal: a virtual machine's vCPU not run by the
host; PX4 SITL's clock and the streamer's deadlines both suffer from it, and nothing inside the
guest can prevent it), and ``run_queue_wait`` per thread group from /proc/self/task/<tid>/schedstat
(the time the kernel kept a runnable thread waiting for a core; a thread woken at its deadline
that waits there is starved by the scheduler, one that does not but is still late waited for the
GIL).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

__all__ = ["CpuMeter", "thread_cpu_s", "process_cpu_s", "host_cpu_s", "run_queue_wait_s", "THREAD_GROUPS"]

#: The groups of the report: (thread-name prefix, group). The event loop (which also runs the
#: link's I/O, the safety checks and the status line) is the main thread.
THREAD_GROUPS: tuple[tuple[str, str], ...] = (
    ("setpoint-streamer", "streamer"),
    ("MainThread", "event_loop_and_link"),
    ("flight-recorder", "recorder"),
    ("replan-", "replanning_client"),
    ("asyncio_", "event_loop_helpers"),
)

_TICK = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01


def _stat_cpu_s(path: Path) -> tuple[str, float] | None:
    """(kernel thread name, utime + stime in s) from a /proc .../stat file, or None."""
    try:
        text = path.read_text()
    except OSError:
        return None
    # "tid (comm) state ...": comm may hold spaces and parentheses, so split at the LAST ')'
    lpar, rpar = text.find("("), text.rfind(")")
    fields = text[rpar + 2 :].split()
    try:
        return text[lpar + 1 : rpar], (int(fields[11]) + int(fields[12])) * _TICK
    except (IndexError, ValueError):
        return None


def thread_cpu_s() -> dict[int, tuple[str, float]] | None:
    """{tid: (kernel thread name, CPU s)} of every thread of this process, or None without /proc."""
    root = Path("/proc/self/task")
    if not root.is_dir():
        return None
    out = {}
    for d in root.iterdir():
        got = _stat_cpu_s(d / "stat")
        if got is not None:
            out[int(d.name)] = got
    return out


def host_cpu_s() -> dict[str, float] | None:
    """Seconds of all cores since boot from /proc/stat's first line: busy (user, nice, system, irq,
    softirq), idle (idle, iowait) and steal; None without /proc."""
    try:
        with open("/proc/stat", "rb") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != b"cpu":
        return None
    v = [int(x) * _TICK for x in fields[1:9]]
    user, nice, system, idle, iowait, irq, softirq, steal = v
    return {"busy": user + nice + system + irq + softirq, "idle": idle + iowait, "steal": steal}


def run_queue_wait_s() -> dict[int, float] | None:
    """{tid: seconds the thread spent runnable but waiting for a core} (schedstat), or None."""
    root = Path("/proc/self/task")
    try:
        tids = [int(t) for t in os.listdir(root)]
    except OSError:
        return None
    out = {}
    for tid in tids:
        try:
            parts = (root / str(tid) / "schedstat").read_text().split()
            out[tid] = int(parts[1]) * 1e-9
        except (OSError, IndexError, ValueError):
            continue
    return out or None


def process_cpu_s(pid: int) -> float | None:
    """CPU s (user + system) of another process so far, or None (gone, or no /proc)."""
    got = _stat_cpu_s(Path(f"/proc/{pid}/stat"))
    return None if got is None else got[1]


def _group(python_name: str | None, kernel_name: str) -> str:
    if python_name is not None:
        for prefix, group in THREAD_GROUPS:
            if python_name.startswith(prefix):
                return group
        return "other_python"
    return "native"


class CpuMeter:
    """``start()`` at the beginning of the span, ``report(...)`` at its end."""

    def __init__(self):
        self.t0: float | None = None
        self._proc0 = 0.0
        self._threads0: dict[int, tuple[str, float]] | None = None
        self._planner0: float | None = None
        self._sender0: float | None = None
        self._host0: dict[str, float] | None = None
        self._wait0: dict[int, float] | None = None

    @property
    def started(self) -> bool:
        return self.t0 is not None

    def start(self, planner_pid: int | None = None, sender_cpu_s: float | None = None) -> None:
        """``sender_cpu_s``: the setpoint sender process's CPU so far (Streamer.sender_cpu_s)."""
        self.t0 = time.monotonic()
        self._sender0 = sender_cpu_s
        self._proc0 = time.process_time()
        self._threads0 = thread_cpu_s()
        self._planner0 = process_cpu_s(planner_pid) if planner_pid is not None else None
        self._host0 = host_cpu_s()
        self._wait0 = run_queue_wait_s()

    def report(self, span: str, planner_pid: int | None = None, sender_cpu_s: float | None = None) -> dict:
        """The span's figures: wall_s, process_pct_one_core (this process), by_thread_pct (the
        groups of THREAD_GROUPS, ``native`` and ``other_python``), native_threads_pct (the native
        threads by kernel name, above 0.5 %), ended_threads_pct, planner_process_pct (the
        planning process, when there is one), sender_process_pct (the setpoint sender process,
        when there is one), total_pct_one_core and cpu_s_per_flight_minute (all the processes)."""
        if self.t0 is None:
            raise RuntimeError("CpuMeter.report before start")
        wall = max(time.monotonic() - self.t0, 1e-9)
        proc = time.process_time() - self._proc0
        pct = lambda s: round(100.0 * s / wall, 2)
        out: dict = {"span": span, "pid": os.getpid(), "wall_s": round(wall, 3), "process_pct_one_core": pct(proc)}
        now = thread_cpu_s()
        if now is None or self._threads0 is None:
            out["by_thread"] = "not measured: no per-thread accounting (/proc) on this system"
        else:
            names = {t.native_id: t.name for t in threading.enumerate()}
            groups: dict[str, float] = {}
            native: dict[str, float] = {}
            for tid, (kname, cpu) in now.items():
                d = cpu - self._threads0.get(tid, (kname, 0.0))[1]
                g = _group(names.get(tid), kname)
                groups[g] = groups.get(g, 0.0) + d
                if g == "native":
                    native[kname] = native.get(kname, 0.0) + d
            out["by_thread_pct"] = {g: pct(s) for g, s in sorted(groups.items(), key=lambda kv: -kv[1])}
            out["native_threads_pct"] = {
                n: pct(s) for n, s in sorted(native.items(), key=lambda kv: -kv[1]) if 100.0 * s / wall >= 0.5
            }
            out["ended_threads_pct"] = pct(max(proc - sum(groups.values()), 0.0))
        planner = None
        if planner_pid is not None and self._planner0 is not None:
            now_p = process_cpu_s(planner_pid)
            if now_p is not None:
                planner = max(now_p - self._planner0, 0.0)
        if planner is not None:
            out["planner_pid"] = planner_pid
            out["planner_process_pct"] = pct(planner)
        sender = None
        if sender_cpu_s is not None and self._sender0 is not None:
            sender = max(sender_cpu_s - self._sender0, 0.0)
            out["sender_process_pct"] = pct(sender)
        total = proc + (planner or 0.0) + (sender or 0.0)
        out["total_pct_one_core"] = pct(total)
        out["cpu_s_per_flight_minute"] = round(60.0 * total / wall, 2)
        host = host_cpu_s()
        if host is not None and self._host0 is not None:
            d = {k: max(host[k] - self._host0[k], 0.0) for k in host}
            all_s = max(sum(d.values()), 1e-9)
            out["host"] = {
                "cores": os.cpu_count(),
                "busy_pct_of_all_cores": round(100.0 * d["busy"] / all_s, 2),
                "steal_pct_of_all_cores": round(100.0 * d["steal"] / all_s, 2),
            }
        wait = run_queue_wait_s()
        if wait is not None and self._wait0 is not None:
            names = {t.native_id: t.name for t in threading.enumerate()}
            groups: dict[str, float] = {}
            for tid, w in wait.items():
                g = _group(names.get(tid), "")
                groups[g] = groups.get(g, 0.0) + max(w - self._wait0.get(tid, 0.0), 0.0)
            out["run_queue_wait_pct"] = {g: pct(w) for g, w in sorted(groups.items(), key=lambda kv: -kv[1])}
        return out

    @staticmethod
    def line(rep: dict) -> str:
        """One console line of a report."""
        parts = [f"ground station {rep['process_pct_one_core']:.1f} % of one core"]
        by = rep.get("by_thread_pct")
        if isinstance(by, dict):
            parts[0] += " (" + ", ".join(f"{g} {v:.1f}" for g, v in by.items() if v >= 0.1) + ")"
        if "sender_process_pct" in rep:
            parts.append(f"setpoint sender process {rep['sender_process_pct']:.1f} %")
        if "planner_process_pct" in rep:
            parts.append(f"planning process {rep['planner_process_pct']:.1f} %")
        parts.append(f"{rep['cpu_s_per_flight_minute']:.1f} CPU-s per flight minute ({rep['span']})")
        host = rep.get("host")
        if host:
            parts.append(
                f"machine {host['busy_pct_of_all_cores']:.0f} % busy, {host['steal_pct_of_all_cores']:.1f} % "
                f"taken by its hypervisor (steal) of {host['cores']} cores"
            )
        return "CPU: " + "; ".join(parts)
