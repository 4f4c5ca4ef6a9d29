"""Closed-loop quadrotor rollouts per second: planner (JAX) vs RotorPy (Python loop).

Rollout: N = 300 steps at 100 Hz of the quadrotor model with lag and saturation on (PX4_SIH by
default: 50 ms thrust/rate lag, 20 m/s^2 thrust, 6 pi rad/s rates, linear drag) under each tracking
policy (SE(3), PX4 cascade), on the paper's minimum-jerk Lissajous references, returning (E, U)
of g = rho E + U. Batches run (a) as the planner runs them (structure-of-arrays scans in chunks,
planner.rollout.rollout_cost_batch) and (b) as a plain jax.vmap of the single rollout; the batch
size that maximises throughput is reported. RotorPy: its SE3Control on its Multirotor
(motor-speed commands, aerodynamics off) stepped in a Python loop on the same reference.

    .venv/bin/python bench/rollouts.py [--quick] [--vehicle px4_sih|hummingbird]

The last printed line is one JSON object (rollouts_per_s, rotorpy_rollouts_per_s, ratio, ...).
Timings are wall-clock on a shared machine (the 1-minute load average is printed); cpu_* figures
divide by this process's CPU time instead.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from planner.lissajous import lissajous_waypoints, sample_amplitudes
from planner.params import HUMMINGBIRD, PX4_SIH
from planner.polynomials import min_jerk, sample
from planner.px4_cascade import PX4CascadePolicy
from planner.quadrotor import Quadrotor, hover_state
from planner.rollout import rollout_cost, rollout_cost_batch
from planner.se3 import SE3Policy

N, DT, RHO, SEED = 300, 0.01, 10.0, 0


def references(n: int, seed: int = SEED):
    amps = sample_amplitudes(jax.random.PRNGKey(seed), n)
    make = jax.jit(jax.vmap(lambda a: sample(min_jerk(lissajous_waypoints(a)), DT, N).r))
    return make(amps).astype(jnp.float32)


def timed(fn, min_seconds: float):
    """(wall rollouts-calls per second, cpu calls per second) after one warm-up call."""
    jax.block_until_ready(fn())
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        jax.block_until_ready(fn())
        n += 1
        wall = time.perf_counter() - t0
        if wall >= min_seconds and n >= 2:
            return n / wall, n / max(time.process_time() - c0, 1e-9)


def bench_planner(system, policy, refs_all, batches, chunk, seconds):
    veh = system.params
    results = {}
    fast = jax.jit(lambda x0, r: rollout_cost_batch(system, policy, x0, r, chunk=chunk))
    plain = jax.jit(jax.vmap(lambda x0, r: rollout_cost(system, policy, x0, r)))
    for B in batches:
        refs = jnp.tile(refs_all, (-(-B // refs_all.shape[0]), 1, 1))[:B]
        x0 = jax.vmap(lambda r: hover_state(veh, r[0, :3], r[0, 12]))(refs)
        for name, f in (("soa", fast), ("vmap", plain)):
            calls, cpu_calls = timed(lambda: f(x0, refs), seconds)  # noqa: B023 - called within this iteration
            results[(name, B)] = (calls * B, cpu_calls * B)
            print(
                f"  {type(policy).__name__:18s} {name:4s} B={B:5d}: {calls * B:10.0f} rollouts/s "
                f"(cpu-time based {cpu_calls * B:10.0f})",
                flush=True,
            )
    E, U = fast(jax.vmap(lambda r: hover_state(veh, r[0, :3], r[0, 12]))(refs_all), refs_all)
    frac = np.asarray(RHO * E / (RHO * E + U))
    return results, frac


def rotorpy_rate(vehicle: str, ref: np.ndarray, n_rollouts: int):
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.vehicles.multirotor import Multirotor

    if vehicle == "hummingbird":
        from rotorpy.vehicles.hummingbird_params import quad_params
    else:
        from rotorpy.vehicles.px4_sihsim_quadx_params import quad_params
    w0 = math.sqrt(quad_params["mass"] * 9.81 / 4 / quad_params["k_eta"])
    t0 = time.perf_counter()
    err = []
    for _ in range(n_rollouts):
        st = {
            "x": ref[0, :3].astype(float),
            "v": np.zeros(3),
            "q": np.array([0, 0, 0, 1.0]),
            "w": np.zeros(3),
            "wind": np.zeros(3),
            "rotor_speeds": np.full(4, w0),
        }
        veh = Multirotor(quad_params, st, control_abstraction="cmd_motor_speeds", aero=False)
        ctl = SE3Control(quad_params)
        e = 0.0
        for k in range(N):
            r = ref[k].astype(float)
            flat = {
                "x": r[0:3],
                "x_dot": r[3:6],
                "x_ddot": r[6:9],
                "x_dddot": r[9:12],
                "x_ddddot": np.zeros(3),
                "yaw": r[12],
                "yaw_dot": r[13],
            }
            st = veh.step(st, ctl.update(k * DT, st, flat), DT)
            e += float(np.sum((st["x"] - ref[k + 1, :3]) ** 2))
        err.append(e)
    return n_rollouts / (time.perf_counter() - t0), float(np.mean(err))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="run in under a minute")
    ap.add_argument("--vehicle", choices=("px4_sih", "hummingbird"), default="px4_sih")
    ap.add_argument("--chunk", type=int, default=64, help="chunk size of the SoA path")
    args = ap.parse_args(argv)
    veh = PX4_SIH if args.vehicle == "px4_sih" else HUMMINGBIRD
    batches = (1024,) if args.quick else (256, 1024, 4096)
    seconds = 1.0 if args.quick else 3.0
    n_rotorpy = 2 if args.quick else 5
    load = os.getloadavg()[0]
    print(
        f"vehicle {veh.name}: tau_thrust {veh.tau_thrust} s, tau_rate {veh.tau_rate} s, "
        f"c in [{veh.c_min}, {veh.c_max:.2f}] m/s^2, rate_max {veh.rate_max[0]:.2f} rad/s, "
        f"drag {veh.drag} N/(m/s); N = {N}, dt = {DT} s; jax {jax.__version__} "
        f"{jax.default_backend()}, {os.cpu_count()} cpus, load average {load:.2f}",
        flush=True,
    )
    refs = references(16)
    system = Quadrotor(veh)
    out = {
        "vehicle": veh.name,
        "N": N,
        "dt": DT,
        "seed": SEED,
        "chunk": args.chunk,
        "load_average_1min": round(load, 2),
    }
    per_policy = {}
    for policy in (SE3Policy(veh), PX4CascadePolicy(veh)):
        res, frac = bench_planner(system, policy, refs, batches, args.chunk, seconds)
        (best_path, best_B), (rate, cpu_rate) = max(res.items(), key=lambda kv: kv[1][0])
        vm = max((v for (p, _), v in res.items() if p == "vmap"), key=lambda v: v[0])
        name = type(policy).__name__
        per_policy[name] = rate
        print(
            f"{name}: best {rate:.0f} rollouts/s ({best_path}, batch {best_B}); vmap best "
            f"{vm[0]:.0f}; rho E / g at rho = {RHO}: min {frac.min():.3f} mean {frac.mean():.3f} "
            f"over {len(frac)} Lissajous references",
            flush=True,
        )
        key = "se3" if name == "SE3Policy" else "px4"
        out.update(
            {
                f"{key}_rollouts_per_s": round(rate),
                f"{key}_best_path": best_path,
                f"{key}_best_batch": best_B,
                f"{key}_cpu_rollouts_per_s": round(cpu_rate),
                f"{key}_vmap_rollouts_per_s": round(vm[0]),
                f"{key}_tracking_fraction_min": round(float(frac.min()), 3),
                f"{key}_tracking_fraction_mean": round(float(frac.mean()), 3),
            }
        )
    rp_rate, rp_err = rotorpy_rate(args.vehicle, np.asarray(refs[0]), n_rotorpy)
    print(
        f"RotorPy SE3Control + Multirotor.step (Python loop, {n_rotorpy} rollouts): {rp_rate:.2f} rollouts/s",
        flush=True,
    )
    rate = min(per_policy.values())
    out.update(
        {"rollouts_per_s": round(rate), "rotorpy_rollouts_per_s": round(rp_rate, 3), "ratio": round(rate / rp_rate, 1)}
    )
    print(f"ratio (slower planner policy / RotorPy): {rate / rp_rate:.0f}x")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
