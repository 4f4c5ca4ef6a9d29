"""The fault matrix as rows (verdicts and figures) and as a Markdown table for the terminal."""

from __future__ import annotations

from groundstation.fault_matrix.cases import FaultCase, Observed


def rows(cases: list[FaultCase], results: list) -> list[dict]:
    """One row per case: fault, expected, observed, time to safe state, data lost, verdict.

    A case that could not be flown (its vehicle did not start) fails with the reason. The tracking
    cost of a lossy flight is given beside the clean run's when both ran.
    """
    clean = next(
        (r for c, r in zip(cases, results, strict=True) if c.name == "clean" and isinstance(r, Observed)), None
    )
    out = []
    for case, r in zip(cases, results, strict=True):
        if not isinstance(r, Observed):
            out.append(_row(case, False, f"not flown: {r}", "-", "-", {}))
            continue
        if not r.triggered:
            passed, observed = (
                False,
                f"the trigger ({case.at_phase} + {case.after_s:g} s) never came; exit {r.exit_code}",
            )
        else:
            passed, observed = case.judge(r)
            if not r.data_ok:
                observed += f"; DATA: {r.data}"
        if clean is not None and r is not clean and r.tracking_rms_m is not None and clean.tracking_rms_m:
            observed += f" (clean {clean.tracking_rms_m:.3f} m, x{r.tracking_rms_m / clean.tracking_rms_m:.2f})"
        if r.t_safe is None:
            safe = "-"
        else:
            safe = f"{r.t_safe:.2f} s ({r.safe_mode})"
            if r.t_disarmed is not None:
                safe += f"; disarmed {r.t_disarmed:.1f} s"
        figures = {
            "exit_code": r.exit_code,
            "t_safe_s": r.t_safe,
            "t_disarmed_s": r.t_disarmed,
            "t_last_setpoint_s": r.t_last_setpoint,
            "failsafes": r.failsafes,
            "tracking_rms_m": r.tracking_rms_m,
            "streamer": {k: r.streamer.get(k) for k in ("sent", "skipped", "max_late_ms", "stop_reason")},
            "ours_after": r.ours_after,
            "notes": r.notes,
        }
        out.append(_row(case, passed, observed, safe, r.data, figures))
    return out


def _row(case: FaultCase, passed: bool, observed: str, safe: str, data: str, figures: dict) -> dict:
    return {
        "case": case.name,
        "fault": case.fault,
        "expected": case.expected,
        "observed": observed,
        "time_to_safe": safe,
        "data_lost": data,
        "passed": bool(passed),
        "figures": figures,
    }


def render(table: list[dict]) -> str:
    head = "| case | fault | expected | observed | time to safe state | data lost | verdict |"
    lines = [head, "|" + "---|" * 7]
    for r in table:
        cells = [
            r["case"],
            r["fault"],
            r["expected"],
            r["observed"],
            r["time_to_safe"],
            r["data_lost"],
            "PASS" if r["passed"] else "FAIL",
        ]
        lines.append("| " + " | ".join(str(c).replace("|", "/") for c in cells) + " |")
    n_pass = sum(r["passed"] for r in table)
    lines.append(f"\n{n_pass} of {len(table)} cases passed")
    return "\n".join(lines)
