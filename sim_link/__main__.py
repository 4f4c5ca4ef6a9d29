"""``python -m sim_link``: a PX4-like software-in-the-loop vehicle on UDP.

Prints one machine-readable line once bound, e.g.
``SIM_LINK_READY port=40123 sysid=1 compid=1 control_port=40124 pid=4711``, then runs until
SIGINT/SIGTERM (exit code 0). Exit code 2 for bad arguments or configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
import signal
import sys

from planner.params import PRESET_NAMES
from sim_link.config import PositionReset, SimConfig, SimConfigError, ThrustLoss, load_yaml, parse_hostport


def _interval(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END in seconds, got {text!r}") from None
    return a, b


def _reset(text: str) -> PositionReset:
    try:
        t, off = text.split(":")
        dx, dy, dz = (float(x) for x in off.split(","))
        return PositionReset(float(t), (dx, dy, dz))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T:DX,DY,DZ (s, m ENU), got {text!r}") from None


def _thrust(text: str) -> ThrustLoss:
    try:
        t, s = text.split(":")
        return ThrustLoss(float(t), float(s))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T:SCALE, got {text!r}") from None


def _param(text: str) -> tuple[str, float]:
    name, sep, val = text.partition("=")
    try:
        return name, float(val)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_link", description=__doc__.split("\n")[0])
    p.add_argument("--config", metavar="YAML", help="vehicle config file (command-line options override it)")
    p.add_argument("--bind", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, required=True, help="UDP port to bind; 0 = ephemeral (printed)")
    p.add_argument(
        "--remote",
        metavar="HOST:PORT",
        help="send to this GCS address until a peer talks (PX4's onboard link: 14580+i -> 14540+i);"
        " without it, the vehicle waits for the first peer and locks onto it",
    )
    p.add_argument("--sysid", type=int)
    p.add_argument("--compid", type=int)
    p.add_argument("--preset", choices=PRESET_NAMES)
    p.add_argument("--policy", choices=("px4_cascade", "se3"))
    p.add_argument("--seed", type=int)
    p.add_argument("--speed", type=float, help="simulation speed factor (PX4_SIM_SPEED_FACTOR)")
    p.add_argument("--no-noise", action="store_true", help="no sensor noise on the telemetry")
    p.add_argument(
        "--estimator",
        choices=("px4", "perfect"),
        help="the estimate's error: px4 (EKF2's position error over SIH's sensors, its heading realignment"
        " after take-off, its reset counter; the default) or perfect (estimate = truth)",
    )
    p.add_argument("--rc", action="store_true", help="an RC transmitter is present")
    p.add_argument("--ready-time", type=float, help="seconds until health checks pass (default 4.0)")
    p.add_argument(
        "--param",
        action="append",
        type=_param,
        default=[],
        metavar="NAME=VALUE",
        help="boot-time parameter value (repeatable)",
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing key (32 bytes or 64 hex digits, mode 600): sign all, require signed input",
    )
    p.add_argument("--stats-file", metavar="PATH", help="write the stats as JSON here (every second and at exit)")
    p.add_argument(
        "--truth-log",
        metavar="PATH",
        help="write the true and the estimated pose here as CSV at 50 Hz (PX4's local NED;"
        " time_boot_us is ODOMETRY.time_usec's clock)",
    )
    p.add_argument(
        "--control-port",
        type=int,
        metavar="PORT",
        help="UDP text control hook ('rc_mode POSCTL', 'rc_loss'); 0 = ephemeral",
    )
    f = p.add_argument_group("faults (seeded)")
    f.add_argument("--loss-rx", type=float, help="drop probability GCS -> vehicle")
    f.add_argument("--loss-tx", type=float, help="drop probability vehicle -> GCS")
    f.add_argument("--latency", type=float, help="added one-way latency, s")
    f.add_argument("--jitter", type=float, help="uniform +- jitter on the latency, s")
    f.add_argument("--link-cut", type=_interval, action="append", metavar="START:END")
    f.add_argument("--estimator-loss", type=_interval, action="append", metavar="START:END")
    f.add_argument("--position-reset", type=_reset, action="append", metavar="T:DX,DY,DZ")
    f.add_argument("--thrust-loss", type=_thrust, action="append", metavar="T:SCALE")
    m = p.add_argument_group("model mismatch (true vehicle vs the controller's nominal one)")
    m.add_argument("--mass-scale", type=float)
    m.add_argument("--drag-scale", type=float)
    m.add_argument("--lag-scale", type=float)
    m.add_argument("--latency-steps", type=int, help="actuation latency in 10 ms control periods")
    return p


def config_from_args(a: argparse.Namespace) -> SimConfig:
    cfg = load_yaml(a.config) if a.config else SimConfig()
    kw = {}
    for k in (
        "bind",
        "port",
        "sysid",
        "compid",
        "preset",
        "policy",
        "seed",
        "speed",
        "stats_file",
        "truth_log",
        "control_port",
    ):
        v = getattr(a, k)
        if v is not None:
            kw[k] = v
    if a.ready_time is not None:
        kw["ready_time"] = a.ready_time
    if a.signing_key:
        from groundstation.wire import signing

        kw["signing_key"] = signing.load_key(a.signing_key)
    if a.remote:
        kw["remote"] = parse_hostport(a.remote)
    if a.rc:
        kw["rc_present"] = True
    if a.estimator:
        kw["estimator"] = dataclasses.replace(cfg.estimator, model=a.estimator)
    if a.no_noise:
        kw["noise"] = dataclasses.replace(cfg.noise, enabled=False)
    if a.param:
        kw["params"] = tuple(dict(cfg.params, **dict(a.param)).items())
    fk = {}
    for k in ("loss_rx", "loss_tx", "latency", "jitter"):
        if getattr(a, k) is not None:
            fk[k] = getattr(a, k)
    for k in ("link_cut", "estimator_loss", "position_reset", "thrust_loss"):
        if getattr(a, k):
            fk[k] = tuple(getattr(a, k))
    if fk:
        kw["faults"] = dataclasses.replace(cfg.faults, **fk)
    mk = {
        k: getattr(a, k)
        for k in ("mass_scale", "drag_scale", "lag_scale", "latency_steps")
        if getattr(a, k) is not None
    }
    if mk:
        kw["mismatch"] = dataclasses.replace(cfg.mismatch, **mk)
    return dataclasses.replace(cfg, **kw)


def _is_loopback(host: str) -> bool:
    import ipaddress

    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


async def _serve(cfg: SimConfig) -> int:
    from sim_link.server import SimVehicle

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    v = SimVehicle(cfg)
    await v.start()
    if not _is_loopback(cfg.bind):
        print(f"sim_link: listening on {cfg.bind} (UDP {v.port}): reachable from other machines", file=sys.stderr)
    extra = f" control_port={v.control_port}" if v.control_port is not None else ""
    print(f"SIM_LINK_READY port={v.port} sysid={cfg.sysid} compid={cfg.compid}{extra} pid={os.getpid()}", flush=True)
    waiter = asyncio.create_task(stop.wait())
    await asyncio.wait({waiter, v._task}, return_when=asyncio.FIRST_COMPLETED)
    failed = v.error is not None
    await v.stop()
    waiter.cancel()
    return 1 if failed else 0


def main(argv=None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        cfg = config_from_args(a)
    except (SimConfigError, ValueError) as e:
        print(f"sim_link: {e}", file=sys.stderr)
        return 2
    # The project's persistent compilation cache (planner.compile_cache, $DYNAWARE_JAX_CACHE):
    # a second sim_link process loads its step program instead of compiling it.
    from planner import compile_cache

    try:
        compile_cache.enable()
    except OSError as e:
        print(f"sim_link: {e}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_serve(cfg))
    except (SimConfigError, ValueError) as e:
        print(f"sim_link: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"sim_link: cannot bind {cfg.bind}:{cfg.port}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
