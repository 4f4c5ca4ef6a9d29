"""``SimVehicle``: the asyncio UDP server that makes the simulated vehicle speak MAVLink as PX4 does.

    async with SimVehicle(SimConfig(port=0)) as v:
        v.port                      # the bound UDP port
        v.stats()                   # frozen StatsSnapshot
        v.clock()                   # simulated seconds since boot
        v.trigger_rc_mode_switch("POSCTL")

One control period (0.01 s simulated; 0.01 / speed wall seconds, on absolute deadlines of the
monotonic clock) runs: faults due -> state machine tick (reference r_t, idle) -> jitted physics
step (policy at 100 Hz, physics sub-stepped at >= 500 Hz) -> telemetry due -> queued
PARAM_VALUEs and STATUSTEXTs. Incoming datagrams are handled as they arrive (timestamped on the
simulated clock). Like PX4's onboard link, the vehicle sends to ``remote`` (if given) until a peer
talks to it, then locks onto that first peer.
"""

from __future__ import annotations

import asyncio
import math
import socket
import sys
import time
from collections import deque

import numpy as np

from groundstation import wire
from groundstation.wire import PX4Mode, Result, signing
from sim_link import physics_out as po
from sim_link.config import SimConfig
from sim_link.estimator import EstimatorErrors
from sim_link.faults import LinkFaults, VehicleFaults
from sim_link.params import CONTROLLER_NAMES, HASH_CHECK, ParamStore, ParamStoreError
from sim_link.stats import (
    CommandRecord,
    FailsafeRecord,
    ModeTransition,
    Stats,
    StatsSnapshot,
    TruthLog,
    classify,
    write_json_atomic,
)
from sim_link.telemetry import Battery, Streams, TelemetryBuilder, make_estimate
from sim_link.vehicle import Setpoint, Vehicle, validate_setpoint

DT = 0.01
STATUSTEXT_QUEUE = 8  # PX4's uORB queue of mavlink_log messages
PARAMS_PER_TICK = 10  # PARAM_REQUEST_LIST streamed at ~1000/s (PX4: 905 in 0.94 s)
# A jerk message pairs with the setpoint of its time_boot_ms or seq (the identity pairs them) when
# received within this much simulated time of it: long enough for two datagrams sent together to
# be read apart by a busy host (back-to-back late steps run up to 10 ticks, 0.1 s, between reads), short
# enough that a stale setpoint never takes a new jerk.
JERK_PAIR_WINDOW = 0.25
INT32_MAX_F = float(2**31 - 1)
BOOT_PARAMS_T = 1.43  # unsolicited PARAM_VALUEs of a first boot (PX4 SITL: 1.43 s)
BOOT_PARAMS = ("MAV_SYS_ID", "SYS_AUTOSTART")


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: SimVehicle):
        self.owner = owner

    def datagram_received(self, data, addr):
        self.owner._on_datagram(data, addr)
        self.owner._drain_socket()

    def error_received(self, exc):  # e.g. ICMP port unreachable when the GCS is gone
        self.owner.stats_.bad["send_error"] += 1


class _ControlProtocol(asyncio.DatagramProtocol):
    """Text control hook: ``rc_mode MODE`` (a pilot's RC mode switch), ``rc_loss``,
    ``position_reset DX,DY,DZ`` (the estimate jumps by that ENU offset now, as a scheduled one does),
    ``estimator_loss SECONDS`` (no valid estimate from now for that long), ``thrust_loss SCALE``
    (every rotor gives SCALE of its commanded thrust from now on)."""

    def __init__(self, owner: SimVehicle):
        self.owner = owner
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        words = data.decode("ascii", errors="replace").split()
        try:
            if len(words) == 2 and words[0] == "rc_mode":
                ok = self.owner.trigger_rc_mode_switch(words[1])
                reply = "ok" if ok else "rejected"
            elif words == ["rc_loss"]:
                self.owner.trigger_rc_loss()
                reply = "ok"
            elif len(words) == 2 and words[0] == "position_reset":
                off = [float(x) for x in words[1].split(",")]
                if len(off) != 3 or not all(math.isfinite(x) for x in off):
                    raise ValueError("position_reset needs DX,DY,DZ (finite metres, ENU)")
                self.owner.trigger_position_reset(off)
                reply = "ok"
            elif len(words) == 2 and words[0] == "estimator_loss":
                seconds = float(words[1])
                if not (0 < seconds < 1e6):
                    raise ValueError("estimator_loss needs a duration in seconds > 0")
                self.owner.veh_faults.lose_estimator(self.owner.clock(), seconds)
                reply = "ok"
            elif len(words) == 2 and words[0] == "thrust_loss":
                scale = float(words[1])
                if not 0.0 <= scale <= 1.5:
                    raise ValueError("thrust_loss needs a scale in [0, 1.5]")
                self.owner.veh_faults.lose_thrust(self.owner.clock(), scale)
                self.owner.stats_.state_changing["thrust_loss"] += 1
                reply = "ok"
            else:
                reply = (
                    "error: commands are 'rc_mode MODE', 'rc_loss', 'position_reset DX,DY,DZ',"
                    " 'estimator_loss SECONDS' and 'thrust_loss SCALE'"
                )
        except ValueError as e:
            reply = f"error: {e}"
        self.transport.sendto(reply.encode(), addr)


class SimVehicle:
    """The vehicle process in one object; an async context manager (see module docstring)."""

    def __init__(self, config: SimConfig | None = None):
        self.cfg = config or SimConfig()
        cfg = self.cfg
        self.d = wire.dialect()
        self.codec = wire.make_codec(cfg.sysid, cfg.compid)
        self.rx_codec = wire.make_codec(cfg.sysid, cfg.compid)  # never keyed: signatures are checked here
        self._verifier: signing.Verifier | None = None
        if cfg.signing_key is not None:
            signing.enable(self.codec, cfg.signing_key, cfg.signing_link_id)
            self._verifier = signing.Verifier(cfg.signing_key)
        try:
            self.params = ParamStore(dict(cfg.params), sysid=cfg.sysid, compid=cfg.compid)
        except ParamStoreError as e:
            raise ValueError(f"vehicle parameters: {e}") from None
        self.vehicle = Vehicle(self.params, ready_time=cfg.ready_time, rc_present=cfg.rc_present)
        self.stats_ = Stats()
        self.link_faults = LinkFaults(cfg.faults, cfg.seed)
        self.veh_faults = VehicleFaults(cfg.faults)
        self.rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0xE57]))
        self.battery = Battery()
        self.streams = Streams(cfg.stream_rates(), cfg.stream_start, self.d)
        self.p_offset = np.zeros(3)  # the estimate's position error (fault injection: resets), ENU m
        self.estimator = EstimatorErrors(cfg.estimator, cfg.seed, DT)
        # The estimate's total error now, (dx, dy, dz ENU m, dpsi rad): the resets plus the model's
        # error; formed in _estimate_error only, and what the controller, the vehicle's estimate,
        # the stats and the truth log all take.
        self.est_error = np.array([*(self.p_offset + self.estimator.position), 0.0])
        self.truth_log: TruthLog | None = None
        self._airborne = False  # the true vehicle off the floor (the last step's contact); boots on it
        self.peer: tuple[str, int] | None = None
        self.peer_locked = False
        self.transport = None
        self._sock: socket.socket | None = None
        self.control_transport = None
        self.control_port: int | None = None
        self._t0 = None
        self._tick_k = 0
        self._task = None
        self._stopping = False
        self._physics = None
        self._pending_spec = None
        self._compiling = False
        self._param_queue: deque = deque()
        self._text_queue: deque = deque(maxlen=STATUSTEXT_QUEUE)
        self._text_id = 0
        self._gcs_seen = False
        self._next_hb = cfg.first_heartbeat
        self._boot_params_sent = False
        self._last_stats_write = 0.0
        self._pending_jerk: dict | None = None
        self._last_seq: int | None = None
        self._v_prev = np.zeros(3)
        self.telemetry: TelemetryBuilder | None = None
        self.error: BaseException | None = None

    # ----------------------------------------------------------------------------- public API
    @property
    def port(self) -> int:
        return self.transport.get_extra_info("sockname")[1]

    def clock(self) -> float:
        """Simulated seconds since boot (time_boot_ms follows it): the time of the last control
        step plus the wall time since it (scaled), at most one control period more. The physics
        defines simulated time, so when the host cannot keep up, the clock falls behind wall time
        rather than running ahead of the vehicle."""
        if self._t0 is None:
            return 0.0
        since = (time.monotonic() - self._tick_wall) * self.cfg.speed
        return self._tick_k * DT + min(max(since, 0.0), DT)

    def wall_elapsed(self) -> float:
        """Wall seconds since boot."""
        return 0.0 if self._t0 is None else time.monotonic() - self._t0

    def stats(self) -> StatsSnapshot:
        return self.stats_.snapshot(self.clock(), self.wall_elapsed())

    def trigger_rc_mode_switch(self, mode) -> bool:
        """A pilot flips the mode switch on the RC: the mode is taken from any GCS."""
        m = mode if isinstance(mode, PX4Mode) else PX4Mode.from_label(str(mode))
        t = self.clock()
        ok = self.vehicle.rc_mode_switch(t, m)
        self.stats_.state_changing["rc_mode_switch"] += 1
        self._drain_vehicle()
        return ok

    def trigger_position_reset(self, offset) -> None:
        """The estimate jumps by ``offset`` (ENU, m) now: EKF2 resetting its position (a GNSS glitch)."""
        self.p_offset = self.p_offset + np.asarray(offset, dtype=float)
        self.estimator.position_reset()
        self.stats_.position_resets += 1

    def trigger_rc_loss(self) -> None:
        self.vehicle.rc_lost(self.clock())
        self._drain_vehicle()

    async def __aenter__(self) -> SimVehicle:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        if self.cfg.truth_log:
            try:
                self.truth_log = TruthLog(self.cfg.truth_log)
            except OSError as e:
                raise ValueError(f"cannot write the truth log {self.cfg.truth_log}: {e}") from None
        from sim_link import physics  # JAX only from here on

        self._physics_mod = physics
        self._nominal = physics.preset(self.cfg.preset)
        mm = self.cfg.mismatch
        self._mismatch = physics.Mismatch(mm.mass_scale, mm.drag_scale, mm.lag_scale, mm.latency_steps)
        spec = self._make_spec()
        await loop.run_in_executor(None, physics.compiled, spec)
        # PX4 SIH boots facing north (NED yaw 0).
        self._physics = physics.Physics(spec, yaw0=float(wire.yaw_ned_to_enu(0.0)))
        self.vehicle.observe(self._physics.out, self.est_error[:3], self.est_error[3])
        self.telemetry = TelemetryBuilder(self.codec, self.cfg, self.vehicle, self.battery, self)
        family = socket.getaddrinfo(self.cfg.bind, self.cfg.port, type=socket.SOCK_DGRAM)[0][0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind((self.cfg.bind, self.cfg.port))
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        if self.cfg.control_port is not None:
            self.control_transport, _ = await loop.create_datagram_endpoint(
                lambda: _ControlProtocol(self), local_addr=(self.cfg.bind, self.cfg.control_port)
            )
            self.control_port = self.control_transport.get_extra_info("sockname")[1]
        self.peer = self.cfg.remote
        self._t0 = time.monotonic()
        self._sched0 = self._t0  # the pacing's anchor: moves when a step was lost (_run)
        self._tick_wall = self._t0
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
        self._write_stats(force=True)
        if self.truth_log is not None:
            try:
                self.truth_log.close()
            except OSError as e:
                print(f"sim_link: cannot write the truth log {self.truth_log.path}: {e}", file=sys.stderr)
        if self.transport is not None:
            self.transport.close()
        if self.control_transport is not None:
            self.control_transport.close()

    # ----------------------------------------------------------------------------- physics
    def _make_spec(self):
        return self._physics_mod.build_spec(
            self.cfg.policy, self._nominal, self.params.cascade(), self._mismatch, DT, self.cfg.physics_rate
        )

    def _rebuild_controller(self) -> None:
        """A controller parameter changed: compile the new step off the hot path, then swap."""
        if self.cfg.policy != "px4_cascade":
            return
        self._pending_spec = self._make_spec()
        if not self._compiling:
            self._compiling = True
            task = asyncio.get_running_loop().create_task(self._compile_pending())
            task.add_done_callback(self._compile_done)

    def _compile_done(self, task) -> None:
        if not task.cancelled() and task.exception() is not None:
            e = task.exception()
            self.stats_.bad["controller_rebuild_error"] += 1
            print(f"sim_link: controller rebuild failed: {type(e).__name__}: {e}", file=sys.stderr)

    async def _compile_pending(self) -> None:
        self._compiling = True
        try:
            while self._pending_spec is not None:
                spec, self._pending_spec = self._pending_spec, None
                if spec == self._physics.spec:
                    continue
                fn = await asyncio.get_running_loop().run_in_executor(None, self._physics_mod.compiled, spec)
                self._physics.swap(spec, fn)
        finally:
            self._compiling = False

    # ----------------------------------------------------------------------------- main loop
    async def _run(self) -> None:
        """Control steps on absolute deadlines, each DT of simulated time. A step that starts more
        than one period late is not made up: the schedule moves to now and the simulated clock
        stays behind the wall clock by the time lost, as PX4 SITL's does on a starved host (its
        clock ran at 0.44-0.99 x real time there, without bursts). Making the steps up would fly
        seconds of physics in a burst under setpoints that could not change meanwhile, and send
        their telemetry at once, stamped seconds in the past."""
        speed = self.cfg.speed
        period = DT / speed
        st = self.stats_
        try:
            while not self._stopping:
                k = self._tick_k + 1
                deadline = self._sched0 + k * period
                delay = deadline - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                else:
                    late = -delay
                    st.max_lateness_s = max(st.max_lateness_s, late)
                    if late > period:
                        st.late_ticks += 1
                        st.clock_lost_s += late * speed  # simulated seconds never simulated
                        self._sched0 += late
                    elif k % 10 == 0:
                        await asyncio.sleep(0)  # let datagrams in between back-to-back steps
                self._tick_k = k
                self._tick_wall = time.monotonic()
                self._tick(k * DT)
                took = time.monotonic() - self._tick_wall
                if took > self.stats_.max_tick_s:
                    self.stats_.max_tick_s = took
        except asyncio.CancelledError:
            raise
        except BaseException as e:  # a bug: keep it visible, never hang silently
            self.error = e
            print(f"sim_link: control loop stopped: {type(e).__name__}: {e}", file=sys.stderr)
            raise

    def _tick(self, t: float) -> None:
        st = self.stats_
        st.control_ticks += 1
        veh = self.vehicle
        for off in self.veh_faults.due_resets(t):
            self.p_offset = self.p_offset + off
            self.estimator.position_reset()
            st.position_resets += 1
        self._estimate_error(t)
        if len(self.estimator.realignments) != len(st.heading_resets):
            st.heading_resets = [(tr, math.degrees(j)) for tr, j in self.estimator.realignments]
        r, idle = veh.tick(t, DT)
        out = self._physics.step(r, self.est_error, self.veh_faults.thrust_scale(t), idle)
        veh.observe(out, self.est_error[:3], self.est_error[3])
        self._airborne = not veh.contact
        self._record_truth(t, out)
        a = (out[po.V] - self._v_prev) / DT
        self._v_prev = out[po.V].copy()
        self.battery.update(DT, self.telemetry.thrust_frac(), veh.armed)
        self._drain_vehicle()

        if t + 1e-9 >= self.cfg.stream_start:
            valid = not self.veh_faults.estimator_lost(t)
            self.telemetry.est = make_estimate(veh.p, veh.v, veh.R, out[po.W], a, self.cfg.noise, self.rng, valid)
            for name in self.streams.due(t):
                try:
                    msg = self.telemetry.build(name, t)
                except (ValueError, OverflowError, TypeError):  # e.g. a non-finite state
                    self.stats_.bad["telemetry_error"] += 1
                    continue
                if msg is not None:
                    self._send(msg)
        if not self._boot_params_sent and t + 1e-9 >= BOOT_PARAMS_T:
            # PX4 announces the parameters rcS set on a first boot (18 on SITL; those it has here).
            self._boot_params_sent = True
            for name in BOOT_PARAMS:
                self._send_param(name)
        if t + 1e-9 >= self._next_hb:
            self._send(self.telemetry.m_heartbeat(t))
            self._next_hb += self.cfg.heartbeat_interval
        for _ in range(min(PARAMS_PER_TICK, len(self._param_queue))):
            self._send_param(self._param_queue.popleft())
        self._write_stats()

    def _estimate_error(self, t: float) -> None:
        """The one place the estimate's total error is formed (``est_error``): the injected resets
        (p_offset) plus the model's position error, and the model's heading error. The model's
        regime follows the true contact with the floor (of the last step)."""
        veh = self.vehicle
        self.estimator.update(t, veh.took_off_since_arm and not veh.landed, self._airborne)
        e = self.est_error
        e[:3] = self.p_offset + self.estimator.position
        e[3] = self.estimator.yaw_error(t)

    def _record_truth(self, t: float, out: np.ndarray) -> None:
        """The ground truth beside the estimate: the error summary in the stats every step, the
        truth log every other step (50 Hz), both in PX4's local NED."""
        veh = self.vehicle
        R = out[po.R]
        yaw_true = wire.yaw_enu_to_ned(math.atan2(R[3], R[0]))  # ENU yaw of the true body, to NED
        yaw_est = wire.yaw_enu_to_ned(veh.yaw)
        self.stats_.estimate_error.add(
            wire.enu_to_ned(self.est_error[:3]), float(wire.wrap_pi(yaw_est - yaw_true)), self._airborne
        )
        log = self.truth_log
        if log is not None and round(t / DT) % 2 == 0:
            try:
                # time_boot_us as TelemetryBuilder.m_odometry stamps ODOMETRY.time_usec
                log.write(
                    int(t * 1e6), wire.enu_to_ned(out[po.P]), float(yaw_true), wire.enu_to_ned(veh.p), float(yaw_est)
                )
            except (OSError, ValueError) as e:  # e.g. a full disk: the flight goes on without it
                self.stats_.bad["truth_log_error"] += 1
                print(f"sim_link: truth log {log.path} stopped: {e}", file=sys.stderr)
                self.truth_log = None
                try:
                    log.close()
                except OSError:
                    pass

    # ----------------------------------------------------------------------------- output
    def _send(self, msg, addr=None) -> None:
        dest = addr or self.peer
        if dest is None or self.transport is None:
            return
        signing.before_pack(self.codec)
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        t = self.clock()
        if self.link_faults.drop("tx", t):
            self.stats_.tx_dropped_by_fault += 1
            return
        self.stats_.tx_by_type[msg.get_type()] += 1
        delay = self.link_faults.delay("tx")
        if delay > 0:
            asyncio.get_running_loop().call_later(delay / self.cfg.speed, self._sendto, buf, dest)
        else:
            self._sendto(buf, dest)

    def _sendto(self, buf: bytes, dest) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(buf, dest)

    def _drain_vehicle(self) -> None:
        """Move the state machine's outputs (texts, transitions, events) to the link and stats."""
        veh, st = self.vehicle, self.stats_
        while veh.transitions:
            tr = ModeTransition(*veh.transitions.pop(0))
            st.append("mode_transitions", tr)
            if tr.to_mode == "AUTO.LAND":
                self._gimbal_commands()
        while veh.arm_events:
            st.append("arm_events", veh.arm_events.pop(0))
        while veh.failsafe_events:
            kind, t, last, delay, action, mode = veh.failsafe_events.pop(0)
            st.append("failsafes", FailsafeRecord(kind, t, last, delay, action, mode))
        while veh.texts:
            sev, text = veh.texts.pop(0)
            self._statustext(sev, text)

    def _gimbal_commands(self) -> None:
        """On AUTO.LAND PX4 itself sends gimbal-manager commands (1001 configure, 1000 pitch/yaw)
        addressed to its own sysid, compid 0, and resends the 1001 with confirmation 1..3 (every
        ~0.55 s): a GCS must ignore commands not addressed to it."""
        sysid, nan = self.cfg.sysid, float("nan")

        def cmd(command, confirmation, *p):
            self._send(self.codec.command_long_encode(sysid, 0, command, confirmation, *p))

        cmd(1001, 0, sysid, 1, -1, -1, 0, 0, 0)
        cmd(1000, 0, nan, nan, nan, nan, 2, 0, 0)
        cmd(1001, 0, -3, -3, -1, -1, 0, 0, 0)
        loop = asyncio.get_running_loop()
        for k in (1, 2, 3):
            loop.call_later(0.55 * k / self.cfg.speed, cmd, 1001, k, sysid, 1, -1, -1, 0, 0, 0)

    def _statustext(self, sev: int, text: str) -> None:
        self.stats_.append("statustexts", (self.clock(), sev, text))
        if self._gcs_seen:
            self._send_text(sev, text)
        else:
            self._text_queue.append((sev, text))  # PX4 queues 8, oldest dropped

    def _send_text(self, sev: int, text: str) -> None:
        chunks = wire.statustext_chunks(text)
        tid = self._text_id  # PX4 numbers every text; the chunks of one text share its id
        self._text_id = (self._text_id + 1) & 0xFFFF
        for i, c in enumerate(chunks):
            self._send(self.codec.statustext_encode(sev, c, tid, i))

    def _send_param(self, name: str, addr=None) -> None:
        if name == HASH_CHECK:
            msg = self.codec.param_value_encode(
                HASH_CHECK.encode(), self.params.hash_wire_value(), wire.MAV_PARAM_TYPE_UINT32, self.params.count, 65535
            )
        else:
            val, ptype, idx = self.params.wire_value(name)
            msg = self.codec.param_value_encode(name.encode(), val, ptype, self.params.count, idx)
        self._send(msg, addr)

    def _ack(self, command: int, result: int, src, addr) -> None:
        self._send(self.codec.command_ack_encode(command, int(result), 0, 0, src[0], src[1]), addr)

    def _write_stats(self, force: bool = False) -> None:
        path = self.cfg.stats_file
        if not path:
            return
        now = time.monotonic()
        if not force and now - self._last_stats_write < self.cfg.stats_interval:
            return
        self._last_stats_write = now
        try:
            write_json_atomic(path, self.stats().to_json())
        except OSError as e:
            self.stats_.bad["stats_write_error"] += 1
            if force:
                print(f"sim_link: cannot write stats file {path}: {e}", file=sys.stderr)

    # ----------------------------------------------------------------------------- input
    def _drain_socket(self) -> None:
        """Read every datagram already waiting. asyncio's transport reads one per loop iteration, and
        with the control loop running late steps back to back on a busy host a GCS's setpoints queued
        for seconds and were flown late (PX4 reads its link promptly): 72 setpoints arrived 2 s after the GCS had
        stopped streaming."""
        sock = self._sock
        for _ in range(1000):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable when the GCS is gone
                self.stats_.bad["send_error"] += 1
                return
            self._on_datagram(data, addr)

    def _on_datagram(self, data: bytes, addr) -> None:
        t = self.clock()
        if self.link_faults.drop("rx", t):
            self.stats_.rx_dropped_by_fault += 1
            return
        delay = self.link_faults.delay("rx")
        if delay > 0:
            asyncio.get_running_loop().call_later(delay / self.cfg.speed, self._process, data, addr)
        else:
            self._process(data, addr)

    def _parse(self, data: bytes) -> list:
        """Parse one datagram on its own (a truncated packet must not swallow the next one)."""
        c = self.rx_codec
        c.buf = bytearray()
        c.buf_index = 0
        c.expected_length = self.d.HEADER_LEN_V1 + 2
        c.have_prefix_error = False
        try:
            msgs = c.parse_buffer(data) or []
        except Exception:
            self.stats_.bad["unparseable"] += 1
            return []
        if c.buf_len() > 0:
            self.stats_.bad["truncated"] += 1
        out = []
        for m in msgs:
            typ = m.get_type()
            if typ == "BAD_DATA":
                reason = getattr(m, "reason", "")
                self.stats_.bad["bad_crc" if "CRC" in reason.upper() else "garbage"] += 1
                continue
            # every packet that parsed counts for the sequence, as in PX4's receiver
            self.stats_.rx_seq.add(m.get_srcSystem(), m.get_srcComponent(), m.get_seq())
            if typ.startswith("UNKNOWN"):
                self.stats_.bad["unknown_id"] += 1
            elif self._verifier is None or self._signature_ok(m, typ):
                out.append(m)
        return out

    def _signature_ok(self, m, typ: str) -> bool:
        """Signing required: a packet goes on only with a valid, fresh signature (or unsigned, of a
        type the spec lets through); anything else is counted and dropped before it can act."""
        verdict = self._verifier.check(m.get_msgbuf(), m.get_srcSystem(), m.get_srcComponent())
        if verdict == "signed" or (verdict == "unsigned" and typ in signing.UNSIGNED_ALLOWED):
            self.stats_.signed_accepted += verdict == "signed"
            return True
        self.stats_.bad[f"signing_{verdict}"] += 1
        return False

    def _process(self, data: bytes, addr) -> None:
        t_start = time.monotonic()
        try:
            self._process_one(data, addr)
        finally:
            took = time.monotonic() - t_start
            if took > self.stats_.max_rx_s:
                self.stats_.max_rx_s = took

    def _process_one(self, data: bytes, addr) -> None:
        st = self.stats_
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        msgs = self._parse(data)
        if msgs and not self.peer_locked:
            self.peer, self.peer_locked = addr, True  # PX4 locks onto the first peer
        for m in msgs:
            try:
                self._handle(m, addr)
            except Exception as e:  # never crash on input
                st.bad["handler_error"] += 1
                if st.bad["handler_error"] <= 3:
                    print(f"sim_link: error handling {m.get_type()}: {type(e).__name__}: {e}", file=sys.stderr)
        self._drain_vehicle()

    def _addressed_to_me(self, m) -> bool:
        ts = getattr(m, "target_system", None)
        tc = getattr(m, "target_component", None)
        if ts is not None and ts not in (0, self.cfg.sysid):
            return False
        if tc is not None and tc not in (0, self.cfg.compid):
            return False
        return True

    def _handle(self, m, addr) -> None:
        st = self.stats_
        typ = m.get_type()
        if not self._addressed_to_me(m):
            st.bad["wrong_target"] += 1
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        t = self.clock()
        cmd = getattr(m, "command", None) if typ in ("COMMAND_LONG", "COMMAND_INT") else None
        st.count_rx(typ, classify(typ, cmd), key=f"{typ}:{cmd}" if cmd is not None else None, src_sysid=src[0])
        h = getattr(self, "_on_" + typ.lower(), None)
        if h is not None:
            h(m, src, addr, t)

    # --- read-only ---------------------------------------------------------------------------
    def _on_heartbeat(self, m, src, addr, t) -> None:
        if m.type == wire.MAV_TYPE_GCS and t >= self.cfg.gcs_heartbeat_ignore and not self._gcs_seen:
            self._gcs_seen = True
            self.stats_.gcs_seen = True
            while self._text_queue:
                self._send_text(*self._text_queue.popleft())

    def _on_timesync(self, m, src, addr, t) -> None:
        if m.tc1 == 0:
            self._send(self.codec.timesync_encode(int(t * 1e9), m.ts1), addr)

    def _on_ping(self, m, src, addr, t) -> None:
        if m.target_system == 0 and m.target_component == 0:
            self._send(self.codec.ping_encode(m.time_usec, m.seq, src[0], src[1]), addr)

    def _on_param_request_read(self, m, src, addr, t) -> None:
        name = wire.param_id_str(m.param_id)
        if m.param_index >= 0:
            name = self.params.name_at(m.param_index)
            if name is None:
                return
        elif name != HASH_CHECK and not self.params.has(name):
            self.stats_.read_only["param_unknown"] += 1
            return  # PX4: an unknown name gets no answer at all
        self._send_param(name, addr)

    def _on_param_request_list(self, m, src, addr, t) -> None:
        self._param_queue.clear()
        self._param_queue.append(HASH_CHECK)
        self._param_queue.extend(self.params.names())

    # --- state-changing --------------------------------------------------------------------------
    def _on_param_set(self, m, src, addr, t) -> None:
        name = wire.param_id_str(m.param_id)
        if not self.params.has(name):
            self.stats_.state_changing["param_set_unknown"] += 1
            return
        try:
            value = self.params.set_from_wire(name, m.param_value)
            self.stats_.append("params_set", (t, name, value))
        except ParamStoreError as e:
            self.stats_.state_changing["param_set_rejected"] += 1
            self._statustext(4, f"[param] {e}"[:120])
        self._send_param(name, addr)
        if name in CONTROLLER_NAMES:
            self._rebuild_controller()

    def _on_command_long(self, m, src, addr, t) -> None:
        p = [float(x) for x in (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)]
        self._command(m.command, p, src, addr, t)

    def _on_command_int(self, m, src, addr, t) -> None:
        p = [float(m.param1), float(m.param2), float(m.param3), float(m.param4), m.x * 1e-7, m.y * 1e-7, float(m.z)]
        self._command(m.command, p, src, addr, t)

    def _command(self, cmd: int, p: list, src, addr, t) -> None:
        veh = self.vehicle
        results: list[int] = []

        def ack(res):
            results.append(int(res))
            self._ack(cmd, res, src, addr)

        if p[4] == INT32_MAX_F and p[5] == INT32_MAX_F:
            ack(Result.DENIED)  # PX4 rejects commands whose param5 and 6 look like INT32_MAX
        elif cmd == wire.CMD_COMPONENT_ARM_DISARM:
            for r in veh.cmd_arm_disarm(t, p):
                ack(r)
        elif cmd == wire.CMD_DO_SET_MODE:
            res = veh.cmd_set_mode(t, p)
            ack(res[0])  # the receiver forwards it: ACCEPTED
            self._drain_vehicle()
            ack(res[1])  # the commander's real result
        elif cmd == wire.CMD_NAV_TAKEOFF:
            for r in veh.cmd_takeoff(t, p, self.cfg.home_alt):
                ack(r)
        elif cmd == wire.CMD_NAV_LAND:
            for r in veh.cmd_land(t):
                ack(r)
        elif cmd == wire.CMD_NAV_RETURN_TO_LAUNCH:
            for r in veh.cmd_rtl(t):
                ack(r)
        elif cmd == wire.CMD_REQUEST_MESSAGE:
            ack(self._request_message(int(p[0]) if math.isfinite(p[0]) else -1, t, addr))
        elif cmd == wire.CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] == 1.0:
                self._send(self.telemetry.m_autopilot_version(t), addr)
            ack(Result.ACCEPTED)
        elif cmd == 519:  # MAV_CMD_REQUEST_PROTOCOL_VERSION
            self._send(self.telemetry.m_protocol_version(t), addr)
            ack(Result.ACCEPTED)
        elif cmd == wire.CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(p[0]) and math.isfinite(p[1]) and self.streams.set_interval(int(p[0]), p[1], t)
            ack(Result.ACCEPTED if ok else Result.UNSUPPORTED)
        else:
            ack(Result.UNSUPPORTED)
        self.stats_.append("commands", CommandRecord(t, int(cmd), tuple(src), tuple(results)))

    def _request_message(self, msg_id: int, t: float, addr) -> int:
        """REQUEST_MESSAGE: the message goes out before the ACK, as PX4 does."""
        names = {148: "AUTOPILOT_VERSION", 300: "PROTOCOL_VERSION"}
        name = names.get(msg_id) or self.streams.name_of(msg_id)
        if name is None and msg_id == self.d.MAVLINK_MSG_ID_HEARTBEAT:
            name = "HEARTBEAT"
        msg = self.telemetry.build(name, t) if name else None
        if msg is None:
            return Result.UNSUPPORTED if name is None else Result.FAILED
        self._send(msg, addr)
        return Result.ACCEPTED

    def _on_set_position_target_local_ned(self, m, src, addr, t) -> None:
        st = self.stats_
        valid, text = validate_setpoint(m.coordinate_frame, m.type_mask)
        if not valid:
            st.setpoints_invalid += 1
            if text:
                self._statustext(2, text)
            return
        tm = m.type_mask
        nan = float("nan")

        def f(bit, v):
            return nan if tm & bit else float(v)

        pos = np.array([f(wire.TM_X, m.x), f(wire.TM_Y, m.y), f(wire.TM_Z, m.z)])
        vel = np.array([f(wire.TM_VX, m.vx), f(wire.TM_VY, m.vy), f(wire.TM_VZ, m.vz)])
        acc = np.array([f(wire.TM_AX, m.afx), f(wire.TM_AY, m.afy), f(wire.TM_AZ, m.afz)])
        yaw = f(wire.TM_YAW, m.yaw)
        yaw_rate = f(wire.TM_YAW_RATE, m.yaw_rate)
        if m.coordinate_frame == wire.MAV_FRAME_BODY_NED:
            yaw_ned = float(wire.yaw_enu_to_ned(self.vehicle.yaw))
            here = wire.enu_to_ned(self.vehicle.p)
            pos = np.where(np.isnan(pos), nan, here + wire.body_ned_to_local_ned(np.nan_to_num(pos), yaw_ned))
            vel = np.where(np.isnan(vel), nan, wire.body_ned_to_local_ned(np.nan_to_num(vel), yaw_ned))
            acc = np.where(np.isnan(acc), nan, wire.body_ned_to_local_ned(np.nan_to_num(acc), yaw_ned))
        used = (
            [pos[i] for i in range(3) if not tm & (1 << i)]
            + [vel[i] for i in range(3) if not tm & (8 << i)]
            + [acc[i] for i in range(3) if not tm & (64 << i)]
        )
        # Finite, and within sane bounds (a float32 controller must not be driven to inf/NaN).
        bounds = [1e5] * sum(1 for i in range(3) if not tm & (1 << i)) + [1e3] * (
            len(used) - sum(1 for i in range(3) if not tm & (1 << i))
        )
        usable = all(math.isfinite(x) and abs(x) <= b for x, b in zip(used, bounds))
        r = wire.setpoint_ned_to_enu(*pos, *vel, *acc, yaw, yaw_rate)
        sp = Setpoint(t=t, r=r, usable=usable, time_boot_ms=int(m.time_boot_ms))
        pj = self._pending_jerk
        if pj is not None and t - pj["t"] <= JERK_PAIR_WINDOW and pj["time_boot_ms"] == sp.time_boot_ms:
            self._apply_jerk(sp, pj)
            self._pending_jerk = None
        st.setpoints_valid += 1
        st.count_setpoint_second(t)
        self.vehicle.on_setpoint(sp)

    def _apply_jerk(self, sp: Setpoint, j: dict) -> None:
        jn = np.array([j["jx"], j["jy"], j["jz"]])
        if np.all(np.isfinite(jn)):
            sp.r[9:12] = wire.ned_to_enu(jn)
            sp.jerk = True
            self.stats_.jerk_matched += 1
        else:
            self.stats_.jerk_unmatched += 1

    def _on_gs_setpoint_jerk(self, m, src, addr, t) -> None:
        """The private jerk message: feed-forward for the setpoint of the same seq / timestamp.
        It pairs with the last setpoint if that came within JERK_PAIR_WINDOW (same time_boot_ms, or the same
        GS_SETPOINT_SEQ seq), else with the next one carrying its time_boot_ms."""
        j = {
            "t": t,
            "time_boot_ms": int(m.time_boot_ms),
            "seq": int(m.seq),
            "jx": float(m.jx),
            "jy": float(m.jy),
            "jz": float(m.jz),
        }
        sp = self.vehicle.last_sp
        if (
            sp is not None
            and not sp.jerk
            and t - sp.t <= JERK_PAIR_WINDOW
            and (sp.time_boot_ms == j["time_boot_ms"] or sp.seq == j["seq"])
        ):
            self._apply_jerk(sp, j)
            return
        if self._pending_jerk is not None:
            self.stats_.jerk_unmatched += 1
        self._pending_jerk = j

    def _on_gs_setpoint_seq(self, m, src, addr, t) -> None:
        seq = int(m.seq)
        if self._last_seq is not None and seq > self._last_seq + 1:
            self.stats_.setpoints_skipped += seq - self._last_seq - 1
        self._last_seq = seq
        sp = self.vehicle.last_sp
        if sp is not None and sp.seq is None and t - sp.t <= JERK_PAIR_WINDOW:
            sp.seq = seq
