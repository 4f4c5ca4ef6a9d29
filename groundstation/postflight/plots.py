"""The PNG plots of a post-flight analysis: position reference vs flown, tracking error, the tracking
cost g = rho E + U per replanning window (measured, predicted g_hat, model rollout) and the setpoint
timing at the sender, each over the flight's phases (take-off, mission, landing) on the ground
station's clock.

matplotlib is imported inside ``write_plots`` (Agg backend): importing this module, or the CLI,
never loads it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from groundstation.postflight.analysis import Analysis

PLOT_XYZ = "plot_xyz.png"
PLOT_ERROR = "plot_error.png"
PLOT_COST = "plot_cost.png"
PLOT_TIMING = "plot_timing.png"

PHASE_COLORS = {"takeoff": "#d9ead3", "mission": "#cfe2f3", "land": "#fce5cd"}


def _shade(ax, phases, windows=()) -> None:
    """Phases as coloured bands, replanning windows as dotted lines (flight time)."""
    for name, a, b in phases:
        ax.axvspan(a, b, color=PHASE_COLORS.get(name, "#eeeeee"), alpha=0.6, lw=0, zorder=0)
    for _, a, b in windows:
        if math.isfinite(a):
            ax.axvline(a, color="0.5", lw=0.6, ls=":", zorder=1)
            ax.axvline(b, color="0.5", lw=0.6, ls=":", zorder=1)


def _phase_handles() -> list:
    """Legend entries of the phase bands."""
    from matplotlib.patches import Patch

    return [Patch(color=c, alpha=0.6, label=n) for n, c in PHASE_COLORS.items()]


def write_plots(a: Analysis, folder: Path) -> list[str]:
    """Write the report's PNGs into ``folder``; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = a.series
    frame = "mission frame" if s.get("frame_known") else "local ENU frame"
    names = []
    ph, wins = s.get("phases", ()), s.get("windows", ())

    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for k, (ax, lab) in enumerate(zip(axes, "xyz")):
        _shade(ax, ph, wins)
        if len(s.get("t_sp", ())):
            ax.plot(s["t_sp"], s["p_sp_m"][:, k], color="#1f5fbf", lw=1.4, label="reference (sent)")
        if len(s.get("t_od", ())):
            ax.plot(s["t_od"], s["p_od_m"][:, k], color="#e07000", lw=1.1, label="odometry (aligned)")
        ax.set_ylabel(f"{lab} [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(
        handles=axes[0].get_legend_handles_labels()[0] + _phase_handles(), loc="upper right", fontsize=8, ncol=5
    )
    axes[-1].set_xlabel("flight time [s] (ground-station clock)")
    fig.suptitle(f"{a.mission}: position, reference vs flown ({frame}; dotted: replanning windows)")
    fig.tight_layout()
    fig.savefig(folder / PLOT_XYZ, dpi=90)
    plt.close(fig)
    names.append(PLOT_XYZ)

    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    _shade(axes[0], ph, wins)
    _shade(axes[1], ph, wins)
    if len(s.get("t_err", ())):
        axes[0].plot(s["t_err"], s["e_norm"], color="#c00000", lw=1.0, label="|p - p_ref|")
        for k, (lab, col) in enumerate(zip("xyz", ("#1b9e77", "#7570b3", "#d95f02"))):
            axes[0].plot(s["t_err"], s["e_mission"][:, k], color=col, lw=0.7, alpha=0.8, label=f"e_{lab}")
        axes[1].plot(s["t_err"], np.degrees(s["e_yaw"]), color="#6a3d9a", lw=1.0, label="wrap(psi - psi_ref)")
    axes[0].set_ylabel("position error [m]")
    axes[1].set_ylabel("yaw error [deg]")
    axes[1].set_xlabel("flight time [s] (ground-station clock)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="0.3", lw=0.5)
    axes[0].legend(
        handles=axes[0].get_legend_handles_labels()[0] + _phase_handles(), fontsize=8, ncol=4, loc="upper right"
    )
    axes[1].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"{a.mission}: tracking error (odometry minus reference, {frame})")
    fig.tight_layout()
    fig.savefig(folder / PLOT_ERROR, dpi=90)
    plt.close(fig)
    names.append(PLOT_ERROR)

    usable = [w for w in a.windows if w.usable]
    fig, ax = plt.subplots(figsize=(max(7.0, 1.6 * len(usable) + 4), 4.2))
    if usable:
        x = np.arange(len(usable))
        bars = [
            (
                "measured g = rho E" + (" + U" if all(w.U is not None for w in usable) else " (no U known)"),
                [w.g for w in usable],
                "#e07000",
            )
        ]
        if all(w.g_hat is not None for w in usable):
            bars.append(("predicted g_hat (learned penalty)", [w.g_hat for w in usable], "#1f5fbf"))
        if all(w.rollout_g is not None for w in usable):
            bars.append(("model rollout g (same reference, logged x_0)", [w.rollout_g for w in usable], "#7f7f7f"))
        width = 0.8 / len(bars)
        for j, (label, vals, col) in enumerate(bars):
            xs = x + (j - (len(bars) - 1) / 2) * width
            ax.bar(xs, vals, width, color=col, label=label)
            for xi, v in zip(xs, vals):
                ax.annotate(
                    f"{v:.4g}", (xi, v), ha="center", va="bottom", fontsize=7, xytext=(0, 2), textcoords="offset points"
                )
        ax.set_xticks(x, [w.name for w in usable])
        ax.set_ylim(0, 1.45 * max(max(v) for _, v, _ in bars))  # room for the legend
        ax.legend(fontsize=8, loc="upper left")
    else:
        ax.text(0.5, 0.5, "no usable replanning window", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylabel(f"tracking cost g (rho = {a.rho:g})")
    ax.set_title(f"{a.mission}: tracking cost per replanning window")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(folder / PLOT_COST, dpi=90)
    plt.close(fig)
    names.append(PLOT_COST)

    t_sp = s.get("t_sp", np.zeros(0))
    fig, ax = plt.subplots(figsize=(10, 3.2))
    _shade(ax, ph, wins)
    if len(t_sp) >= 2:
        nominal = 1.0 / a.setpoint_timing["rate_hz_nominal"]
        ax.plot(t_sp[1:], (np.diff(t_sp) - nominal) * 1e3, ".", ms=2, color="#333333", label="period - nominal")
    ax.set_ylabel("setpoint period deviation [ms]")
    ax.set_xlabel("flight time [s] (ground-station clock)")
    ax.set_title(f"{a.mission}: setpoint timing at the sender (nominal {a.setpoint_timing['rate_hz_nominal']:g} Hz)")
    ax.grid(alpha=0.3)
    ax.legend(handles=ax.get_legend_handles_labels()[0] + _phase_handles(), fontsize=8, ncol=4, loc="upper right")
    fig.tight_layout()
    fig.savefig(folder / PLOT_TIMING, dpi=90)
    plt.close(fig)
    names.append(PLOT_TIMING)
    return names
