"""The paper's Figs. 5-8 from simulation rows (matplotlib, Agg, no display needed).

Uses matplotlib's object API (``Figure`` + the Agg canvas) so no global backend is touched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from .columns import INDEX

FloatArray = NDArray[np.float64]

TRAJ_TITLE = {
    "I": "Traj.I (Eq. 25, ω = 1 rad/s)",
    "II": "Traj.II (Eq. 26)",
    "III": "Traj.III (Traj.I at ω = 3 rad/s)",
}
STYLE = {
    "nmpc": {"color": "tab:blue", "label": "NMPC"},
    "pid": {"color": "tab:red", "label": "PID"},
    "dmc": {"color": "tab:green", "label": "DMC"},
    "none": {"color": "tab:gray", "label": "none"},
}
ALPHA_COLORS = ("black", "tab:orange", "tab:green", "tab:purple", "tab:blue", "tab:red")


def _title(traj: str) -> str:
    return TRAJ_TITLE.get(traj, f"trajectory {traj}")


def _figure(n: int) -> tuple[Figure, list]:  # type: ignore[type-arg]
    fig = Figure(figsize=(9.0, 3.3 * n), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(n, 1, i + 1) for i in range(n)]
    return fig, axes


def _col(rows: FloatArray, name: str) -> FloatArray:
    return rows[:, INDEX[name]]


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, format="png")
    return path


def fig_tau_h(path: Path, runs: Mapping[tuple[str, float], FloatArray], trajectories: Sequence[str],
              alphas: Sequence[float], controller: str) -> Path:
    """Fig. 5: tau_h [N m] for each alpha, one panel per trajectory; ``runs[(traj, alpha)]``."""
    fig, axes = _figure(len(trajectories))
    for ax, letter, traj in zip(axes, "abcdef", trajectories, strict=False):
        for color, a in zip(ALPHA_COLORS, alphas, strict=False):
            rows = runs[(traj, a)]
            label = f"α = {a:g}" + (" (no assistance)" if a == 0 else "")
            ax.plot(_col(rows, "t"), _col(rows, "tau_h"), color=color, lw=1.3, label=label)
        ax.set_title(f"({letter}) Required user torque τ_h, {_title(traj)}, {controller.upper()} force control")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("τ_h [N m]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    fig.suptitle("Fig. 5: user torque for different assistance coefficients α")
    return _save(fig, path)


def _compare(path: Path, runs: Mapping[tuple[str, str], FloatArray], trajectories: Sequence[str],
             controllers: Sequence[str], what: str, F_limits: tuple[float, float] | None = None) -> Path:
    fig, axes = _figure(len(trajectories))
    for ax, letter, traj in zip(axes, "abcdef", trajectories, strict=False):
        first = runs[(controllers[0], traj)]
        t = _col(first, "t")
        if what == "force":
            ax.plot(t, _col(first, "F_sr"), color="0.55", lw=4.0, alpha=0.6, label="reference F_sr (Eq. 13)", zorder=1)
        for c in controllers:
            rows = runs[(c, traj)]
            st = STYLE.get(c, {"color": None, "label": c})
            col = {"force": "F_s", "error": "error", "effort": "F_m"}[what]
            ax.plot(_col(rows, "t"), _col(rows, col), color=st["color"], lw=1.1, zorder=2,
                    label=f"{st['label']}: " + {"force": "F_s", "error": "e = F_sr − F_s", "effort": "F_m"}[what])
        if F_limits is not None:
            for v, name in zip(F_limits, ("F_m_min", "F_m_max"), strict=True):
                ax.axhline(v, color="black", lw=1.0, ls=":")
                ax.annotate(f"{name} = {v:g} N", (t[-1], v), xytext=(-4, -12 if v > 0 else 4),
                            textcoords="offset points", ha="right", fontsize=8)
        if what == "error":
            _zoom_past_startup(ax, [runs[(c, traj)] for c in controllers])
        ax.set_title(f"({letter}) {_title(traj)}")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel({"force": "spring force [N]", "error": "force error [N]", "effort": "motor force F_m [N]"}[what])
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    names = " vs ".join(STYLE.get(c, {"label": c})["label"] for c in controllers)
    fig.suptitle({"force": f"Fig. 6: force tracking, {names}",
                  "error": f"Fig. 7: force tracking error, {names}",
                  "effort": f"Fig. 8: control effort, {names}, with the force limits"}[what])
    return _save(fig, path)


#: Errors of the first STARTUP seconds (spring unloaded at t = 0) may be drawn off scale, with a note.
STARTUP = 0.5


def _zoom_past_startup(ax: Any, rows_list: Sequence[FloatArray]) -> None:
    """Scale the error axis to t >= STARTUP when the start-up transient would flatten the rest; say so."""
    t = rows_list[0][:, INDEX["t"]]
    late = t >= STARTUP
    if t[-1] < 4 * STARTUP or not np.any(late):
        return
    e_all = np.concatenate([r[:, INDEX["error"]] for r in rows_list])
    e_late = np.concatenate([r[late, INDEX["error"]] for r in rows_list])
    lim = 1.2 * float(np.max(np.abs(e_late)))
    if lim <= 0 or float(np.max(np.abs(e_all))) <= 1.5 * lim:
        return
    ax.set_ylim(-lim, lim)
    ax.text(0.01, 0.03, f"start-up (t < {STARTUP:g} s) off scale: e from {e_all.min():.3g} to {e_all.max():.3g} N",
            transform=ax.transAxes, fontsize=8, va="bottom", ha="left",
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"})


def fig_force(path: Path, runs: Mapping[tuple[str, str], FloatArray], trajectories: Sequence[str],
              controllers: Sequence[str]) -> Path:
    """Fig. 6: F_sr and F_s [N] per controller; ``runs[(controller, traj)]``."""
    return _compare(path, runs, trajectories, controllers, "force")


def fig_error(path: Path, runs: Mapping[tuple[str, str], FloatArray], trajectories: Sequence[str],
              controllers: Sequence[str]) -> Path:
    """Fig. 7: the force error F_sr - F_s [N] per controller."""
    return _compare(path, runs, trajectories, controllers, "error")


def fig_effort(path: Path, runs: Mapping[tuple[str, str], FloatArray], trajectories: Sequence[str],
               controllers: Sequence[str], F_m_min: float, F_m_max: float) -> Path:
    """Fig. 8: the motor force F_m [N] per controller with the limits F_m_min, F_m_max."""
    return _compare(path, runs, trajectories, controllers, "effort", (F_m_min, F_m_max))


def fig_run(path: Path, rows: FloatArray, title: str) -> Path:
    """One run at a glance: arm angle, forces, motor force, torques (for the examples)."""
    fig, axes = _figure(4)
    t = _col(rows, "t")
    axes[0].plot(t, _col(rows, "phi"), label="φ")
    axes[0].set_ylabel("arm angle φ [rad]")
    axes[1].plot(t, _col(rows, "F_sr"), "k--", label="F_sr (reference)")
    axes[1].plot(t, _col(rows, "F_s"), label="F_s (spring)")
    axes[1].set_ylabel("force [N]")
    axes[2].plot(t, _col(rows, "F_m"), color="tab:red", label="F_m (motor)")
    axes[2].set_ylabel("motor force [N]")
    axes[3].plot(t, _col(rows, "tau_req"), "k--", label="τ_req (Eq. 5)")
    axes[3].plot(t, _col(rows, "tau_e"), label="τ_e (actuator)")
    axes[3].plot(t, _col(rows, "tau_h"), label="τ_h (user)")
    axes[3].set_ylabel("torque [N m]")
    for ax in axes:
        ax.set_xlabel("time t [s]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)
