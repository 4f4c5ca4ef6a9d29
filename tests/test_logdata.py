"""Flight folders written by the real Recorder from a direct closed-loop rollout (a synthetic but
real-file flight: known truth, known clock offset), read back by groundstation.postflight.flight_log, analysed by
groundstation.postflight.analysis and turned into training data; plus the TIMESYNC clock alignment.

``synthetic_flight`` is imported by tests/test_analysis.py too.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from groundstation import wire
from groundstation.flight.mission_config import flown_minimum_jerk, parse_mission
from groundstation.flight.planning import MissionFrame, plan_mission
from groundstation.postflight import analysis, flight_log, report, timealign
from groundstation.recording.recorder import Recorder, RecorderConfig
from groundstation.research import flight_data

REPO = Path(__file__).resolve().parents[1]
THETA = 1234.5678  # vehicle clock minus ground clock [s]
UP, DOWN = 0.0015, 0.0025  # one-way TIMESYNC delays [s]: the midpoint estimate is off by (UP - DOWN) / 2
ODOM_LATENCY = 0.004  # odometry receive time minus its vehicle stamp (in ground time) [s]
HOVER = 0.45  # MPC_THR_HOVER the vehicle reports
T0 = 5000.0  # ground monotonic time at the recorder start (flight time 0) [s]


def mission_for(policy: str, windows: int = 2):
    raw = yaml.safe_load((REPO / "flight_configs" / "default.yaml").read_text())
    raw["name"] = f"synthetic_{policy}"
    raw["vehicle"]["policy"] = policy
    raw["trajectory"]["lissajous"]["windows"] = windows
    # Minimum jerk: the analysis is under test, not the planner, and the shipped penalties are
    # each for one (policy, vehicle): there is none for SE(3) on PX4's SIH vehicle.
    flown_minimum_jerk(raw)
    raw["timing"].update(hover_before_s=1.0, hover_after_s=1.0)
    return parse_mission(raw, source=f"<synthetic {policy}>")


@dataclasses.dataclass(frozen=True)
class Truth:
    """The simulated flight: plan times tp (K,), local references refs (K, 14), states p, v, R, c,
    w at those times, inputs u (K, 4) (u[k] applied over [tp[k], tp[k+1]))."""

    mission: object
    plan: object
    frame: MissionFrame
    tp: np.ndarray
    refs: np.ndarray
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    c: np.ndarray
    w: np.ndarray
    u: np.ndarray
    E_steps: np.ndarray  # |p - p_ref|^2 + wrap(yaw - yaw_ref)^2 per step
    q_steps: np.ndarray  # (u - u_hover)^T D (u - u_hover) per step


def simulate(policy: str) -> Truth:
    import jax.numpy as jnp

    from planner.cost import CostWeights
    from planner.geometry import yaw_of
    from planner.rollout import rollout_jit

    m = mission_for(policy)
    plan, rep = plan_mission(m)
    assert rep.ok
    frame = MissionFrame(origin=(2.0, -1.0, 1.5), heading=0.7)
    tp = plan.t_start + m.trajectory.dt_s * np.arange(int(round(plan.duration / m.trajectory.dt_s)) + 1)
    refs = frame.reference_to_local(plan.evaluate(tp))
    system, pol, qp = analysis.system_and_policy(m, {"MPC_THR_HOVER": 0.5})
    x0 = system.hover_state(p=refs[0, 0:3], yaw=float(refs[0, 12]))
    ro = rollout_jit(system, pol, x0, jnp.asarray(refs, jnp.float32), CostWeights())
    p, v, R = (np.asarray(a, float) for a in (ro.xs.p, ro.xs.v, ro.xs.R))
    yaw = np.array([float(yaw_of(jnp.asarray(r))) for r in R])
    u = np.vstack([np.asarray(ro.us, float), np.asarray(ro.us[-1:], float)])
    du = u - np.array([qp.gravity, 0, 0, 0])
    return Truth(
        mission=m,
        plan=plan,
        frame=frame,
        tp=tp,
        refs=refs,
        p=p,
        v=v,
        R=R,
        c=np.asarray(ro.xs.c, float),
        w=np.asarray(ro.xs.w, float),
        u=u,
        E_steps=np.sum((p - refs[:, 0:3]) ** 2, axis=1) + wire.wrap_pi(yaw - refs[:, 12]) ** 2,
        q_steps=np.sum(1e-3 * du * du, axis=1),
    )


class _Clock:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


def _msg(codec, rx, name, *args):
    """A pymavlink message as the link would deliver it (packed and parsed again)."""
    m = getattr(codec, name + "_encode")(*args)
    return wire.parse_datagram(rx, m.pack(codec))[0]


def synthetic_flight(
    root: Path,
    truth: Truth,
    *,
    timesync: bool = True,
    attitude_target: bool = True,
    params: bool = True,
    rerun: bool = False,
) -> Path:
    """Record ``truth`` as a flight with the real Recorder: setpoints at 100 Hz, ODOMETRY at 25 Hz,
    ATTITUDE_TARGET at 100 Hz (thrust normalised with HOVER), TIMESYNC both ways at 1 Hz, the
    mission's transitions, plan and windows, the frame event. Returns the flight folder."""
    m = truth.mission
    veh = wire.make_codec(1, 1)
    gcs = wire.make_codec(217, 190)
    rx = wire.make_codec(217, 190)
    clock = _Clock(T0)
    rec = Recorder(root, m.name, clock=clock, config=RecorderConfig(rerun=rerun), mission_yaml=m.to_yaml())
    rec.start()
    t_fly = T0 + 3.0  # ground time of plan time t_start (OFFBOARD accepted)
    tg = t_fly + (truth.tp - truth.tp[0])
    seg = [(s.name, s.t0, s.t1) for s in truth.plan.segments]
    if params:
        for name, value in (
            ("MPC_THR_HOVER", HOVER),
            ("MPC_THR_MIN", 0.12),
            ("MPC_THR_MAX", 1.0),
            ("MPC_TILTMAX_AIR", 45.0),
        ):
            rec.record_mavlink_in(_msg(veh, rx, "param_value", name.encode(), value, 9, 100, 1), T0 + 0.5)
    times, refs = truth.plan.sample(0.05)
    rec.record_plan(T0 + 1.0, times, refs, kind="plan", name="plan", method="min_jerk")
    for s in truth.plan.segments:
        if s.waypoints is not None:
            ts = times[(times >= s.t0 - 1e-9) & (times <= s.t1 + 1e-9)]  # as the runner records them
            rec.record_plan(
                T0 + 1.0,
                ts,
                truth.plan.evaluate(ts),
                kind="window",
                name=s.name,
                method=s.method,
                waypoints=s.waypoints,
            )
    rec.record_event(
        "info",
        "frame",
        source="mission",
        t=T0 + 1.0,
        data={"origin": list(truth.frame.origin), "heading": truth.frame.heading},
    )
    prev = "offboard"
    for name, a, _ in seg:
        to = "takeoff" if name == "takeoff" else "land" if name == "land" else "mission"
        rec.record_event(
            "transition",
            f"{prev} -> {to}",
            source="mission",
            t=t_fly + a - truth.tp[0],
            data={"from": prev, "to": to, "detail": name},
        )
        prev = to
    rec.record_event(
        "transition", "land -> done", source="mission", t=tg[-1] + 0.5, data={"from": "land", "to": "done"}
    )
    for k in range(len(tg)):
        rec.record_setpoint(tg[k], float(truth.tp[k]), truth.refs[k].copy(), seq=k, lateness=0.0)
        tv = tg[k] + THETA
        if k % 4 == 0:
            q = wire.matrix_to_quat_wxyz(truth.R[k])
            yaw = math.atan2(truth.R[k][1, 0], truth.R[k][0, 0])
            rec.record_odometry(
                tg[k] + ODOM_LATENCY, tv, truth.p[k].copy(), truth.v[k].copy(), yaw, q_wxyz=q, w_body=truth.w[k].copy()
            )
        if attitude_target:
            thr = truth.u[k, 0] * HOVER / 9.81  # PX4's normalised thrust: c = g thr / hover
            frd = wire.body_rates_flu_to_frd(truth.u[k, 1:4])
            rec.record_mavlink_in(
                _msg(
                    veh,
                    rx,
                    "attitude_target",
                    int(tv * 1000) & 0xFFFFFFFF,
                    128,
                    [1.0, 0.0, 0.0, 0.0],
                    *map(float, frd),
                    float(thr),
                ),
                tg[k] + ODOM_LATENCY,
            )
    if timesync:
        t = T0 + 0.2
        while t < tg[-1]:
            ts1 = int(round(t * 1e9))
            rec.record_mavlink_out(_msg(gcs, rx, "timesync", 0, ts1), t)
            tc1 = int(round((t + UP + THETA) * 1e9))
            rec.record_mavlink_in(_msg(veh, rx, "timesync", tc1, ts1), t + UP + DOWN)
            # The vehicle's own request half a second later, and our answer.
            tv_send = t + 0.5 + THETA
            rec.record_mavlink_in(_msg(veh, rx, "timesync", 0, int(round(tv_send * 1e9))), t + 0.5 + DOWN)
            t += 1.0
    clock.t = tg[-1] + 1.0
    rec.close(exit_status=0, reason="synthetic")
    return rec.folder.path


def window_truth(truth: Truth, name: str) -> tuple[float, float, int]:
    """(E, U, first index) of the truth over window ``name``."""
    s = next(s for s in truth.plan.segments if s.name == name)
    N = truth.mission.trajectory.window_steps
    i0 = int(round((s.t0 - truth.tp[0]) / truth.mission.trajectory.dt_s))
    return float(truth.E_steps[i0 : i0 + N + 1].sum()), float(truth.q_steps[i0 : i0 + N].sum()), i0


# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def truth_px4():
    return simulate("px4_cascade")


@pytest.fixture(scope="module")
def truth_se3():
    return simulate("se3")


@pytest.fixture(scope="module")
def flight_px4(truth_px4, tmp_path_factory):
    return synthetic_flight(tmp_path_factory.mktemp("px4"), truth_px4)


# --------------------------------------------------------------------------------------------
# Time alignment
# --------------------------------------------------------------------------------------------


def test_timealign_recovers_a_known_offset_from_synthetic_timesync():
    rt, ow = timealign.synthetic_exchange(-73.25, 120, up_s=0.002, down_s=0.002, jitter_s=0.004, seed=3)
    al = timealign.estimate(rt, ow)
    assert al.model == "line"
    assert abs(al.theta(rt.s[60]) - (-73.25)) < 3e-4
    assert abs(al.rtt_min_s - 0.004) < 1e-3 and al.latency_s == pytest.approx(al.rtt_min_s / 2)
    assert al.rtt_median_s > al.rtt_min_s  # the jitter is there, the filter ignored it
    assert al.one_way_violation_s == 0.0
    # vehicle stamps map back onto the ground clock
    tv = rt.c[10:20]
    assert np.allclose(al.to_ground(tv), tv + 73.25, atol=3e-4)


def test_timealign_follows_drift_and_refuses_without_round_trips():
    rt, ow = timealign.synthetic_exchange(5.0, 200, jitter_s=0.002, drift=80e-6, seed=4)
    al = timealign.estimate(rt, ow)
    assert al.drift * 1e6 == pytest.approx(80.0, abs=5.0)
    assert abs(al.theta(rt.s[-1]) - (5.0 + 80e-6 * (rt.s[-1] - rt.s[0]))) < 3e-4
    with pytest.raises(timealign.AlignmentError, match="no TIMESYNC round trip"):
        timealign.estimate(timealign.RoundTrips([], [], []))


def test_timealign_a_stepping_clock_is_followed_piecewise():
    rt, _ = timealign.synthetic_exchange(1.0, 80, seed=5)
    c = rt.c.copy()
    c[40:] += 0.05  # the vehicle clock fell 50 ms behind, once
    al = timealign.estimate(timealign.RoundTrips(rt.s, c, rt.r))
    assert al.model == "piecewise"
    assert abs(al.theta(rt.s[10]) - 1.0) < 1e-3 and abs(al.theta(rt.s[70]) - 1.05) < 1e-3


# --------------------------------------------------------------------------------------------
# Reading and analysing a synthetic real-file flight
# --------------------------------------------------------------------------------------------


def test_load_flight_reads_what_the_recorder_wrote(flight_px4, truth_px4):
    log = flight_log.load_flight(flight_px4)
    assert log.recovery is None
    assert [w.name for w in log.windows] == ["mission[0]", "mission[1]"]
    assert log.frame.heading == pytest.approx(0.7) and log.frame.origin == (2.0, -1.0, 1.5)
    assert log.params["MPC_THR_HOVER"] == pytest.approx(HOVER)
    assert len(log.setpoints.t) == len(truth_px4.tp)
    assert np.allclose(log.setpoints.r, truth_px4.refs, atol=1e-9)
    assert log.attitude_target.n == len(truth_px4.tp)
    assert len(log.round_trips.s) > 10 and len(log.one_way.a) > 10
    al = timealign.estimate(log.round_trips, log.one_way)
    # offsets are vehicle time minus FLIGHT time (ground monotonic - T0)
    assert al.theta0 == pytest.approx(THETA + T0 + (UP - DOWN) / 2, abs=1e-5)


def test_analysis_reproduces_the_true_cost_of_the_flight(flight_px4, truth_px4):
    a = analysis.analyze(flight_log.load_flight(flight_px4), analysis.AnalysisOptions(rollout=False))
    assert a.time_alignment["aligned"]
    assert a.time_alignment["offset_vs_monotonic_s"] == pytest.approx(THETA + (UP - DOWN) / 2, abs=1e-5)
    assert [w.usable for w in a.windows] == [True, True]
    for w in a.windows:
        E, U, _ = window_truth(truth_px4, w.name)
        # the 0.5 ms alignment error and the 25 Hz odometry interpolation stay far below 1 %
        assert w.E == pytest.approx(E, rel=1e-2)
        assert w.U == pytest.approx(U, rel=1e-3)  # 100 Hz ATTITUDE_TARGET: exact up to float32
        assert w.g == pytest.approx(10.0 * E + U, rel=1e-2)
        assert w.U_samples == 300
        assert w.lag_s is not None and 0.0 < w.lag_s < 1.0  # the cascade lags on the draggy SIH
    assert a.overall["g"] == pytest.approx(sum(a.rho * w.E + w.U for w in a.windows))
    assert a.setpoint_timing["gaps"] == 0 and a.setpoint_timing["skipped"] == 0


def test_analysis_without_attitude_target_reports_E_only(truth_px4, tmp_path):
    folder = synthetic_flight(tmp_path, truth_px4, attitude_target=False)
    a = analysis.analyze(flight_log.load_flight(folder), analysis.AnalysisOptions(rollout=False))
    assert all(w.usable and w.U is None and w.g_is_rho_E_only for w in a.windows)
    assert a.overall["g_is_rho_E_only"] and a.overall["U"] is None
    assert any("no ATTITUDE_TARGET" in n for n in a.notes)
    E, _, _ = window_truth(truth_px4, "mission[0]")
    assert a.windows[0].g == pytest.approx(10.0 * E, rel=1e-2)


def test_analysis_without_timesync_says_the_clocks_are_not_aligned(truth_px4, tmp_path):
    folder = synthetic_flight(tmp_path, truth_px4, timesync=False)
    a = analysis.analyze(flight_log.load_flight(folder), analysis.AnalysisOptions(rollout=False))
    assert a.time_alignment["aligned"] is False
    assert a.notes[0].startswith("CLOCKS NOT ALIGNED")
    md = report.report_markdown(a, [])
    assert "Clocks NOT aligned" in md
    # receive times (4 ms late) were used, and the figures say so rather than hiding it
    assert all(w.usable for w in a.windows)


def test_a_truncated_mcap_is_recovered_and_said_so(flight_px4, tmp_path):
    folder = tmp_path / flight_px4.name
    shutil.copytree(flight_px4, folder)
    mc = folder / "flight.mcap"
    data = mc.read_bytes()
    mc.write_bytes(data[: int(len(data) * 0.7)])  # what a SIGKILL leaves behind
    log = flight_log.load_flight(folder)
    assert log.recovery is not None and log.recovery.truncated
    assert log.mcap_path.name == flight_log.RECOVERED_NAME
    assert any("truncated" in n for n in log.notes)
    assert mc.read_bytes() == data[: int(len(data) * 0.7)]  # the original is left as it was
    assert 0 < len(log.setpoints.t)


def test_missing_or_corrupt_flight_files_are_clear_errors(tmp_path, flight_px4):
    with pytest.raises(flight_log.FlightLogError, match="no such flight folder"):
        flight_log.load_flight(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(flight_log.FlightLogError, match="no flight.mcap"):
        flight_log.load_flight(empty)
    bad = tmp_path / "bad"
    shutil.copytree(flight_px4, bad)
    (bad / "flight.mcap").write_bytes(b"this is not an MCAP file at all, just text" * 10)
    with pytest.raises(flight_log.FlightLogError, match="not an MCAP file"):
        flight_log.load_flight(bad)
    nomission = tmp_path / "nomission"
    shutil.copytree(flight_px4, nomission)
    (nomission / "mission.yaml").write_text("name: [unclosed\n")
    with pytest.raises(flight_log.FlightLogError, match="mission.yaml"):
        flight_log.load_flight(nomission)


# --------------------------------------------------------------------------------------------
# Training data
# --------------------------------------------------------------------------------------------


def test_dataset_of_flights_is_in_planner_layout_and_mission_frame(flight_px4, truth_px4, tmp_path):
    from groundstation.storage import penalty_io
    from planner import dataset as dsm

    out = tmp_path / "flights.npz"
    meta = flight_data.build_dataset([flight_px4, flight_px4], out)
    assert meta["samples"] == 4 and meta["policy"] == "px4_cascade" and meta["vehicle"] == "px4_sih"
    assert [s["windows"] for s in meta["sources"]] == [["mission[0]", "mission[1]"]] * 2
    ds = penalty_io.load_dataset(out)
    assert ds.size == 4 and ds.config.policy == "px4_cascade" and ds.config.N == 300
    refs = np.asarray(dsm.references(ds))
    assert refs.shape == (4, 301, 14)
    # references are the plan's windows in mission coordinates (the frame's rotation undone)
    seg = next(s for s in truth_px4.plan.segments if s.name == "mission[1]")
    want = truth_px4.plan.evaluate(seg.t0 + 0.01 * np.arange(301))
    assert np.allclose(refs[1], want, atol=2e-4)
    E, U, i0 = window_truth(truth_px4, "mission[1]")
    assert ds.E[1] == pytest.approx(E, rel=1e-2) and ds.U[1] == pytest.approx(U, rel=1e-3)
    p0 = truth_px4.frame.position_to_mission(truth_px4.p[i0])
    assert np.allclose(ds.x0["p"][1], p0, atol=1e-3)
    assert ds.flown.shape == (4, 21, 3)
    assert np.allclose(ds.flown[1, -1], truth_px4.frame.position_to_mission(truth_px4.p[i0 + 300]), atol=2e-3)
    assert np.all(ds.family["has_U"] == 1)


def test_dataset_refuses_to_mix_policies(flight_px4, truth_se3, tmp_path):
    se3 = synthetic_flight(tmp_path / "se3", truth_se3)
    with pytest.raises(flight_data.FlightDatasetError, match="refusing to mix policies.*px4_cascade.*se3"):
        flight_data.build_dataset([flight_px4, se3], tmp_path / "mixed.npz")
    assert not (tmp_path / "mixed.npz").exists()

    class Args:
        folders = [str(flight_px4), str(se3)]
        out = str(tmp_path / "mixed.npz")
        flown_stride = 15
        skip_e_only = False
        label = "truth"

    assert flight_data.run_dataset(Args) == 2
    Args.folders = [str(se3)]
    assert flight_data.run_dataset(Args) == 0
    assert flight_data.read_dataset_meta(Args.out)["policy"] == "se3"


def test_dataset_flags_windows_without_input_cost(truth_px4, tmp_path):
    folder = synthetic_flight(tmp_path, truth_px4, attitude_target=False)
    meta = flight_data.build_dataset([folder], tmp_path / "e_only.npz")
    assert meta["e_only_samples"] == 2
    with np.load(tmp_path / "e_only.npz") as z:
        assert np.all(np.isnan(z["U"])) and np.all(z["family_has_U"] == 0) and np.all(np.isfinite(z["E"]))
    with pytest.raises(flight_data.FlightDatasetError, match="no usable replanning window"):
        flight_data.build_dataset([folder], tmp_path / "none.npz", skip_e_only=True)


# --------------------------------------------------------------------------------------------
# The log book (groundstation logs)
# --------------------------------------------------------------------------------------------


def test_log_book_lists_each_folder_with_its_own_analysis_and_says_what_a_broken_one_lacks(
    flight_px4, tmp_path, capsys
):
    from groundstation.cli import main

    root = tmp_path / "logs"
    root.mkdir()
    good = root / flight_px4.name
    shutil.copytree(flight_px4, good)
    assert main(["analyze", str(good)]) == 0  # analysis.json and report.md, as after a flight
    a = json.loads((good / "analysis.json").read_text())
    summary = json.loads((good / "summary.json").read_text())
    # killed mid-flight: the MCAP cut where a SIGKILL leaves it, no summary.json, never analysed
    killed = root / "20991231T235959Z_killed"
    shutil.copytree(flight_px4, killed)
    (killed / "summary.json").unlink()
    for name in ("analysis.json", "report.md"):
        (killed / name).unlink(missing_ok=True)
    mc = killed / "flight.mcap"
    mc.write_bytes(mc.read_bytes()[: mc.stat().st_size // 2])
    broken = root / "20000101T000000Z_broken"
    shutil.copytree(flight_px4, broken)
    (broken / "summary.json").write_text("{not json")
    (root / "notes").mkdir()  # not a flight folder: not listed
    capsys.readouterr()

    assert main(["logs", str(root), "--json"]) == 0
    entries = json.loads(capsys.readouterr().out)
    assert [Path(e["folder"]).name for e in entries] == [killed.name, good.name, broken.name]  # newest first
    k, g, b = entries
    assert g["problem"] is None and g["report"] is True
    assert g["g"] == pytest.approx(a["overall"]["g"]) and g["rms_m"] == pytest.approx(a["overall"]["rms_position_m"])
    assert g["exit_status"] == summary["exit_status"] and g["mission"] == summary["mission"]
    assert g["vehicle"] == "px4_sih/px4_cascade" and g["planner"] == "min_jerk"
    assert "no summary.json" in k["problem"] and k["g"] is None and k["report"] is False
    assert k["mission"] == summary["mission"]  # from its mission.yaml
    assert "summary.json unreadable" in b["problem"] and b["exit_status"] is None

    assert main(["logs", str(root)]) == 0
    table = capsys.readouterr().out
    assert f"{killed.name}: no summary.json" in table and f"{a['overall']['g']:.1f}" in table
    assert "notes" not in table
    assert main(["logs", str(tmp_path / "none")]) == 8
    assert "no such folder" in capsys.readouterr().err
