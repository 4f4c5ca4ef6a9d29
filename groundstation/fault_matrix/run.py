"""Running one fault case: a vehicle, the fault relay, the ground station as its own process
(``python -m groundstation fly``, exactly what an operator runs), the fault at its trigger, and
the outcome measured from the relay's witness, the vehicle's counters (sim_link) and the logs.
"""

from __future__ import annotations

import asyncio
import functools
import json
import os
import re
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from groundstation import wire
from groundstation.fault_matrix.cases import FaultCase, Observed
from groundstation.fault_matrix.relay import DOWN, UP, FaultRelay, VehicleEvent
from groundstation.flight.rehearsal import SimLinkError, SimLinkProcess
from groundstation.postflight.flight_log import FlightLogError, resolve_mcap
from groundstation.recording import mcap_file

QGC_SYSID, QGC_COMPID = 255, 190


class CaseError(Exception):
    """The case could not be run (its vehicle did not start); not a verdict on the ground station."""


class SimLinkVehicle:
    """A sim_link process for one case: the relay adopts the socket sim_link sends to."""

    name = "sim_link"

    def __init__(self, folder: Path, seed: int, *, preset: str, policy: str, sysid: int):
        self.folder = folder
        self.proc = SimLinkProcess(
            folder,
            extra_args=["--seed", str(seed)],
            stats_file=folder / "vehicle_stats.json",
            sysid=sysid,
            preset=preset,
            policy=policy,
        )

    def start(self) -> socket.socket:
        try:
            self.proc.start()
        except SimLinkError as exc:
            raise CaseError(f"sim_link did not start: {exc}") from None
        sock, self.proc.gcs_sock = self.proc.gcs_sock, None  # the relay owns it now
        return sock

    def control(self, command: str) -> str:
        return self.proc.control(command)

    def stats(self) -> dict | None:
        return self.proc.stats()

    def stop(self) -> None:
        self.proc.stop()
        self.proc.cleanup()


class ExternalVehicle:
    """A vehicle already running that sends to 127.0.0.1:``port`` (PX4 SITL: 14540)."""

    name = "px4"

    def __init__(self, port: int):
        self.port = port

    def start(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", self.port))
        except OSError as exc:
            s.close()
            raise CaseError(f"cannot bind 127.0.0.1:{self.port} for the relay: {exc.strerror}") from None
        return s

    def control(self, command: str) -> str:
        raise CaseError(f"{command!r}: this vehicle has no fault hook (sim_link only)")

    def stats(self) -> dict | None:
        return None

    def stop(self) -> None:
        pass


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class _GroundStation:
    """``python -m groundstation fly`` as a child; its output lines collected as they come."""

    def __init__(self, proc: asyncio.subprocess.Process):
        self.proc = proc
        self.lines: list[str] = []
        self._new = asyncio.Event()
        self._reader = asyncio.ensure_future(self._read())

    @classmethod
    async def start(cls, args: list[str], log_path: Path) -> _GroundStation:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "groundstation",
            *args,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            env=env,
        )
        gs = cls(proc)
        gs.log_path = log_path
        return gs

    async def _read(self) -> None:
        with open(self.log_path, "w") as out:
            while True:
                raw = await self.proc.stdout.readline()
                if not raw:
                    break
                line = raw.decode(errors="replace").rstrip("\n")
                out.write(line + "\n")
                self.lines.append(line)
                self._new.set()
        self._new.set()

    async def wait_line(self, pattern: str, timeout_s: float) -> str | None:
        rx = re.compile(pattern)
        i = 0
        t_end = time.monotonic() + timeout_s
        while True:
            while i < len(self.lines):
                if rx.search(self.lines[i]):
                    return self.lines[i]
                i += 1
            if self._reader.done() or time.monotonic() >= t_end:
                return None
            self._new.clear()
            try:
                await asyncio.wait_for(self._new.wait(), max(0.01, t_end - time.monotonic()))
            except TimeoutError:
                pass

    async def wait(self, timeout_s: float) -> int | None:
        try:
            return await asyncio.wait_for(self.proc.wait(), timeout_s)
        except TimeoutError:
            self.proc.kill()
            await self.proc.wait()
            return None
        finally:
            await asyncio.wait_for(self._reader, 10)

    def first(self, pattern: str) -> str | None:
        rx = re.compile(pattern)
        return next((ln for ln in self.lines if rx.search(ln)), None)


@dataclass(frozen=True)
class MissionFacts:
    """What the judges need to know of the mission (read from it, not assumed)."""

    gcs_sysid: int
    target_sysid: int
    offboard_loss_timeout_s: float
    preset: str
    policy: str


def mission_facts(mission_path: Path) -> MissionFacts:
    from groundstation.flight.mission_config import load_mission

    m = load_mission(mission_path)
    return MissionFacts(
        m.link.gcs_sysid,
        m.link.target_sysid,
        float(m.failsafe.offboard_loss_timeout_s),
        m.vehicle.preset,
        m.vehicle.policy,
    )


async def _second_gcs(relay: FaultRelay, target_sysid: int, mode: str, stop: asyncio.Event) -> None:
    """QGroundControl's identity: heartbeats at 1 Hz and parameter reads; with ``mode``, one
    DO_SET_MODE to it (what an operator's click in QGC sends)."""
    codec = wire.make_codec(QGC_SYSID, QGC_COMPID)
    sent_mode = False
    while not stop.is_set():
        relay.inject_up(codec.heartbeat_encode(6, 8, 0, 0, 4).pack(codec))
        relay.inject_up(codec.param_request_read_encode(target_sysid, 1, b"COM_OF_LOSS_T", -1).pack(codec))
        if mode and not sent_mode:
            px4 = wire.PX4Mode.from_label(mode)
            msg = codec.command_long_encode(target_sysid, 1, wire.CMD_DO_SET_MODE, 0, 1, px4.main, px4.sub, 0, 0, 0, 0)
            relay.inject_up(msg.pack(codec))
            sent_mode = True
        try:
            await asyncio.wait_for(stop.wait(), 1.0)
        except TimeoutError:
            pass


def _start_hogs(n: int) -> list:
    import subprocess

    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL) for _ in range(n)]


def _observe(
    case: FaultCase,
    vehicle_name: str,
    relay: FaultRelay,
    facts: MissionFacts,
    *,
    exit_code,
    gs: _GroundStation,
    t_trig: float | None,
    t_kill_epoch: float | None,
    folder: Path | None,
    stats: dict | None,
) -> Observed:
    w = relay.witness
    t0 = t_trig if t_trig is not None else float("inf")
    before = [e for e in w.events if e.t < t0]
    after = [e for e in w.events if e.t >= t0]
    if stats is not None and t_trig is not None and w.vehicle_time(t_trig) is not None:
        # sim_link's own record, on its clock: exact even while its telemetry was cut.
        before, after = _vehicle_record(stats, t_trig, w.vehicle_time(t_trig))
    safe = _left_our_flight(before[-1] if before else None, after)
    disarmed = next((e for e in after if not e.armed), None)
    ours = w.setpoint_times
    last_sp = max(ours) if ours else None
    last = w.events[-1] if w.events else None
    final = "-" if last is None else f"{'armed' if last.armed else 'disarmed'} {last.mode} {last.landed or ''}".strip()
    on_ground = last is not None and not last.armed and last.landed in ("ON_GROUND", None)
    # What of ours reached the vehicle after the point where nothing more should have:
    # the link's return (a cut) or someone else's mode plus 1 s (the hand-over's reaction time).
    if case.action.kind == "cut" and t_trig is not None:
        t_quiet = t_trig + case.action.seconds
    elif safe is not None:
        t_quiet = safe.t + 1.0
    else:
        t_quiet = float("inf")
    set_mode = [c for c in w.commands if c[0] > t_quiet and c[1] == wire.CMD_DO_SET_MODE and c[2] == facts.gcs_sysid]
    ours_after = {"setpoints": sum(1 for t in ours if t > t_quiet), "set_mode": len(set_mode)}
    ended = (
        gs.first(r"^\[\s*(abort_hold|abort_land|ended_by_pilot|aborted)\]")
        or gs.first(r"^\[\s*done\]")
        or (gs.lines[-1] if gs.lines else "no output")
    )
    ended = re.sub(r"\s+", " ", ended.strip())
    summary = {}
    data, data_ok = "no log folder", False
    replan_events, replanned_windows = [], []
    if folder is not None:
        try:
            summary = json.loads((folder / "summary.json").read_text())
        except (OSError, ValueError):
            summary = {}
        try:
            mcap_path, rep = resolve_mcap(folder)
            try:
                replan_events, replanned_windows = _replan_record(mcap_path)
            except (mcap_file.McapFileError, OSError) as exc:  # said in the verdict, never a crash
                replan_events = [{"message": f"replanning record unreadable: {type(exc).__name__}: {exc}"}]
            if rep is None:
                data = "none lost: MCAP closed" + (", summary written" if summary else ", NO summary")
                data_ok = bool(summary)
            else:
                last_s = rep.last_log_time_ns / 1e9 if rep.last_log_time_ns else None
                if t_kill_epoch is not None and last_s is not None:
                    gap = t_kill_epoch - last_s
                    data = f"MCAP recovered: {rep.messages} messages, up to {gap:.2f} s before the kill"
                    data_ok = gap < 1.0
                else:
                    data = f"MCAP truncated (recovered {rep.messages} messages) without a kill"
        except FlightLogError as exc:
            data = f"MCAP unreadable: {exc}"
    fs = [] if stats is None else list(stats.get("failsafes", []))
    foreign = None
    if stats is not None:
        foreign = int(stats.get("state_changing_by_sysid", {}).get(str(QGC_SYSID), 0))
    tr = summary.get("tracking") or {}
    gap = None
    if t_trig is not None:
        ts = [t for t in ours if t >= t_trig - 1.0]
        if len(ts) >= 2:
            gap = max(b - a for a, b in zip(ts, ts[1:], strict=False))
    replans = [re.sub(r"\s+", " ", ln.strip()) for ln in gs.lines if re.search(r"replan mission\[\d+\]", ln)]
    return Observed(
        case=case.name,
        vehicle=vehicle_name,
        exit_code=exit_code,
        triggered=t_trig is not None,
        ended_by=ended,
        t_safe=None if safe is None else safe.t - t0,
        safe_mode=None if safe is None else (safe.mode if safe.armed else f"disarmed {safe.mode}"),
        t_disarmed=None if disarmed is None else disarmed.t - t0,
        t_last_setpoint=None if last_sp is None or t_trig is None else last_sp - t0,
        final=final,
        on_ground=on_ground,
        ours_after=ours_after,
        failsafes=fs,
        offboard_loss_timeout_s=facts.offboard_loss_timeout_s,
        tracking_rms_m=tr.get("rms_m"),
        streamer=summary.get("streamer") or {},
        data=data,
        data_ok=data_ok,
        state_changing_foreign=foreign,
        max_setpoint_gap_s=gap,
        ever_armed=any(e.armed for e in w.events),
        replanning="; ".join(replans) if replans else None,
        replan_events=replan_events,
        replanned_windows=replanned_windows,
        replan_windows=(summary.get("replanning") or {}).get("windows"),
    )


def _vehicle_record(stats: dict, t_trig: float, tv_trig: float) -> tuple[list, list]:
    """sim_link's mode transitions and arm events before and after the trigger, as witness events
    on our clock (its sim time mapped through the trigger instant; speed 1)."""
    items = [(m["t"], "mode", m["to_mode"]) for m in stats.get("mode_transitions", [])]
    items += [(a[0], "armed", bool(a[1])) for a in stats.get("arm_events", [])]
    items.sort(key=lambda x: x[0])
    armed, mode, before, after = False, None, [], []
    for tv, what, value in items:
        if what == "mode":
            mode = value
        else:
            armed = value
        if mode is not None:
            (after if tv >= tv_trig else before).append(VehicleEvent(t_trig + (tv - tv_trig), tv, armed, mode, None))
    return before, after


def _left_our_flight(at_trigger: VehicleEvent | None, after: list) -> VehicleEvent | None:
    """The first event after the trigger that takes the vehicle out of armed OFFBOARD (our
    flight): another mode, or disarmed. Before it has been in armed OFFBOARD nothing counts (a
    case that starts at connect sees the vehicle's AUTO.LOITER on the ground first)."""
    flying = at_trigger is not None and at_trigger.armed and at_trigger.mode == "OFFBOARD"
    for e in after:
        if e.armed and e.mode == "OFFBOARD":
            flying = True
        elif flying:
            return e
    return None


async def run_case(
    case: FaultCase,
    *,
    mission_path: Path,
    vehicle,
    out_dir: Path,
    seed: int,
    facts: MissionFacts,
    plan_timeout_s: float = 240.0,
    flight_timeout_s: float = 180.0,
) -> Observed:
    """Fly ``mission_path`` once with ``case``'s fault; ``vehicle`` is a SimLinkVehicle or an
    ExternalVehicle (started by the caller), stopped here."""
    out_dir.mkdir(parents=True, exist_ok=True)
    loop = asyncio.get_running_loop()
    vsock = await loop.run_in_executor(None, vehicle.start)
    relay = FaultRelay(vsock, _free_udp_port(), seed=seed, target_sysid=facts.target_sysid)
    hogs: list = []
    background: list[asyncio.Task] = []  # the second GCS, while the flight lasts
    stop_gcs = asyncio.Event()
    t_trig = t_kill = None
    folder = None
    gs = None
    try:
        await relay.start()
        relay.impair(UP, case.up)
        relay.impair(DOWN, case.down)
        gs = await _GroundStation.start(
            [
                "fly",
                str(mission_path),
                "--url",
                f"udp://127.0.0.1:{relay.gs_addr[1]}",
                "--yes",
                "--log-root",
                str(out_dir / "logs"),
                *_drill_args(case),
            ],
            out_dir / "groundstation.out",
        )
        line = await gs.wait_line(rf"^\[\s*{case.at_phase}\]", plan_timeout_s)
        if line is not None:
            await asyncio.sleep(case.after_s)
            if gs.proc.returncode is None:
                t_trig = time.monotonic()
                t_kill = await _act(case, gs, relay, vehicle, facts, hogs, background, stop_gcs)
        code = await gs.wait(flight_timeout_s)
        for h in hogs:
            h.kill()
        # Watch the vehicle settle: disarmed on the ground, or the case's time is up.
        t_end = time.monotonic() + case.settle_s
        while time.monotonic() < t_end and not (relay.witness.armed is False and relay.witness.landed == "ON_GROUND"):
            await asyncio.sleep(0.2)
        stop_gcs.set()
        for task in background:
            await task
        printed = gs.first(r"^log folder: ")
        folders = sorted(p for p in (out_dir / "logs").glob("*") if p.is_dir())
        # A killed ground station never printed its folder: the one folder of this case's root.
        folder = Path(printed.split(": ", 1)[1]) if printed else (folders[-1] if len(folders) == 1 else None)
        if code == -signal.SIGKILL:
            code = None  # killed by the case, not an exit
        await asyncio.sleep(1.2)  # one more stats period of the vehicle
    finally:
        for h in hogs:
            h.kill()
        if gs is not None and gs.proc.returncode is None:  # the case failed to run: end the flight
            gs.proc.send_signal(signal.SIGCONT)
            gs.proc.kill()
            await gs.proc.wait()
        relay.close()
        await loop.run_in_executor(None, vehicle.stop)
    stats = vehicle.stats()
    # Off the event loop: reading the flight's MCAP took hundreds of ms on a busy machine, and
    # this loop relays the other case's flight meanwhile (--jobs 2): that relay stalled 340 ms
    # and the other case's odometry watchdog tripped on it.
    obs = await loop.run_in_executor(
        None,
        functools.partial(
            _observe,
            case,
            vehicle.name,
            relay,
            facts,
            exit_code=code,
            gs=gs,
            t_trig=t_trig,
            t_kill_epoch=t_kill,
            folder=folder,
            stats=stats,
        ),
    )
    obs.notes.append(
        f"relay forwarded up {relay.forwarded[UP]} down {relay.forwarded[DOWN]}, "
        f"dropped up {relay.dropped[UP]} down {relay.dropped[DOWN]}"
    )
    (out_dir / "observed.json").write_text(json.dumps(obs.__dict__, indent=1, default=str))
    return obs


async def _act(case, gs, relay, vehicle, facts, hogs, background, stop_gcs) -> float | None:
    """Do the case's action now; returns the wall time of a kill (for the data-loss check). Hog
    processes go to ``hogs``, the second GCS's task to ``background`` (it runs until ``stop_gcs``)."""
    a = case.action
    if a.kind == "cut":
        relay.cut(a.direction, a.seconds)
    elif a.kind == "mute":
        relay.mute(a.direction, a.msgid, a.seconds)
    elif a.kind == "signal":
        t = time.time()
        gs.proc.send_signal(getattr(signal, a.signal))
        return t
    elif a.kind == "vehicle":
        reply = await asyncio.get_running_loop().run_in_executor(None, vehicle.control, a.command)
        if reply != "ok":
            raise CaseError(f"vehicle refused {a.command!r}: {reply}")
    elif a.kind == "hog":
        hogs.extend(_start_hogs(a.count))
    elif a.kind == "second_gcs":
        background.append(asyncio.ensure_future(_second_gcs(relay, facts.target_sysid, a.mode, stop_gcs)))
    elif a.kind == "freeze":
        gs.proc.send_signal(signal.SIGSTOP)
        try:
            await asyncio.sleep(a.seconds)
        finally:
            gs.proc.send_signal(signal.SIGCONT)
    elif a.kind in ("loop_stall", "planner_raise"):
        gs.proc.send_signal(signal.SIGUSR1)  # the drill given to ``fly --drill`` (_drill_args)
    elif a.kind == "kill_planner":
        pids = _planning_processes(gs.proc.pid)
        if not pids:
            raise CaseError("the ground station has no planning process to kill (does the mission replan?)")
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
    return None


def _drill_args(case: FaultCase) -> list[str]:
    """``fly --drill ...`` for a case whose action is a drill fired by SIGUSR1."""
    a = case.action
    if a.kind == "loop_stall":
        return ["--drill", f"loop_stall={a.seconds:g}"]
    if a.kind == "planner_raise":
        return ["--drill", "planner_raise"]
    return []


def _replan_record(mcap_path: Path) -> tuple[list[dict], list[dict]]:
    """The flight's event log as to replanning: each replanning event (its message and data:
    window k, spliced, reason) and each window re-solved in flight that was recorded (name,
    spliced, reason), from the MCAP."""
    events, windows = [], []
    topics = [mcap_file.TOPIC_EVENTS, mcap_file.TOPIC_PLAN]
    for m in mcap_file.read_messages(mcap_path, topics=topics):
        d = m.data
        if m.topic == mcap_file.TOPIC_EVENTS:
            if d.get("source") == "replan":
                events.append({"message": str(d.get("message", "")), **(d.get("data") or {})})
        elif d.get("kind") == "window" and (d.get("diagnostics") or {}).get("replanned"):
            diag = d["diagnostics"]
            windows.append({"name": d.get("name"), "spliced": diag.get("spliced"), "reason": diag.get("reason")})
    return events, windows


def _planning_processes(pid: int) -> list[int]:
    """The ground station's multiprocessing children (the planning process), from /proc."""
    out = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            children = open(f"/proc/{pid}/task/{tid}/children").read().split()
        except OSError:
            continue
        for c in children:
            try:
                cmd = open(f"/proc/{c}/cmdline", "rb").read().replace(b"\0", b" ")
            except OSError:
                continue
            if b"spawn_main" in cmd:
                out.append(int(c))
    return out
