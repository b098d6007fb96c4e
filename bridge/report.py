"""Plots and Markdown reports of runs: the paper's Figures 4-15, report.md, compare.md.

How it works: every figure is drawn on a bare ``matplotlib.figure.Figure`` with
the Agg canvas (no pyplot, no display, no global backend switch) from the
column dict of ``bridge.logging.read_log``. Series are decimated to at most
``MAX_POINTS`` points by a min/max envelope per bucket, so the chattering of
the super-twisting estimators stays visible while plotting stays fast. A
figure whose columns are absent is not drawn; its ``FigureResult`` says why,
and the report prints that note instead of an image. Style follows the paper:
measured signal black, reference red dash-dot.

Controller telemetry looked up by name (architecture.md "Log"): ``e2_<c>``
(second error, the quantity ``xi1_<c>`` tracks, equations.md section 6),
``xi1_<c>``, ``xi2_<c>``, ``delta_<c>`` for c in x, y, z, phi, theta, psi; and
the motor loop's ``xi_omega1_<i>``, ``xi_omega2_<i>``, ``xi_i1_<i>``,
``xi_i2_<i>``, ``delta_omega_<i>``, ``delta_i_<i>`` and, when logged, the
errors ``e_omega_<i>``, ``e_i_<i>`` (i = 1..4, section 7). ``phi_d_rad`` and
``theta_d_rad`` fall back to the controller's ``ctl_phi_d_rad``/``ctl_theta_d_rad``
when the standard columns are NaN.

Summaries are read nested (``metrics``/``expectations``) or flat as the
runner's summary.json (metrics at the top level, rows under ``expect``).

Runs through MAVLink (summary ``mode`` "mock" or "px4") get more from their run
directory (``write_run_extras``, called by ``write_report``): the paper's
Fig. 15 (Section 5.3, position and tracking error through PX4) for PX4 runs,
what the companion flew on (``state_source``), its measured position
(offboard.f64, the autopilot's estimate) against the truth (sim_truth.f64)
joined on the HIL clock with the error RMS per axis, and PX4's own estimate
from px4.ulg (pyulog) overlaid. A missing or broken file costs one line of
the report, never the report.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from .metrics import compute_metrics

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _canvas(figsize: tuple[float, float]) -> Figure:
    """A bare Figure on the Agg canvas. matplotlib is imported here, at the first figure (~0.4 s), so a
    report without figures (``quadlink run --no-figures``) never pays for it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


_IN_VIEW_LOCATOR: Any = None


def _in_view_locator() -> Any:
    """A fresh matplotlib AutoLocator that returns only the ticks inside the view.

    The stock locator also returns the steps just outside the view, and the axis builds a full
    tick (three lines, two texts) for each of them only to skip it at drawing: a quarter of the
    ticks built for the paper run's figures (1199 -> 915), ~4 % of their CPU. The ticks drawn, their
    labels and their format are the same: the PNGs are the same bytes (tests/test_figures_fast.py).
    """
    global _IN_VIEW_LOCATOR
    if _IN_VIEW_LOCATOR is None:
        from matplotlib.ticker import AutoLocator

        class InViewLocator(AutoLocator):
            def __call__(self) -> Any:
                vmin, vmax = self.axis.get_view_interval()
                locs = np.asarray(self.tick_values(vmin, vmax))
                lo, hi = min(vmin, vmax), max(vmin, vmax)
                if not hi > lo:
                    return locs
                tol = (hi - lo) * 1e-9  # looser than the axis' own 1e-10: every tick it would draw stays
                return locs[(locs >= lo - tol) & (locs <= hi + tol)]

        _IN_VIEW_LOCATOR = InViewLocator
    return _IN_VIEW_LOCATOR()


def _import_matplotlib() -> None:
    """Import what figures need, before forking workers, so that each does not import it again."""
    from matplotlib.backends import backend_agg  # noqa: F401
    import mpl_toolkits.mplot3d  # noqa: F401

MAX_POINTS = 2000  # per series; >= 2 points per pixel column of a 4-inch panel at 90 dpi
DPI = 90
LEGEND_LOC = "best"  # affordable: series are decimated before the legend scans them
MEAS = {"color": "black", "linewidth": 1.0}
REF = {"color": "red", "linestyle": "-.", "linewidth": 1.0}
AXES = ("x", "y", "z")
ATT = ("phi", "theta", "psi")
ATT_SYM = {"phi": "φ", "theta": "θ", "psi": "ψ"}
# Labels are plain Unicode text (DejaVu Sans has the Greek letters, the subscript digits and the minus),
# not mathtext: parsing a "$...$" label costs ~3 ms of pyparsing, ~15 % of the figures' CPU.
SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")
MINUS = "\u2212"


@dataclass(frozen=True)
class FigureResult:
    """One figure of a report: ``filename`` relative to the output dir, or None with a ``note`` why not."""

    key: str
    title: str
    filename: str | None
    note: str | None = None


# ----------------------------------------------------------------------------- helpers

def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` samples of (t, y): per bucket its min and its max, in time order.

    Keeps the envelope of fast (chattering) signals that plain striding would alias.
    """
    n = int(y.size)
    if n <= max_points:
        return t, y
    b = math.ceil(n / max(1, (max_points - 1) // 2))  # bucket length: 2 points per bucket + the last sample
    nb = math.ceil(n / b)
    pad = nb * b - n
    # NaN never wins min/max unless a whole bucket is NaN (then that NaN point keeps the gap).
    lo = np.concatenate([np.where(np.isnan(y), np.inf, y), np.full(pad, np.inf)]).reshape(nb, b)
    hi = np.concatenate([np.where(np.isnan(y), -np.inf, y), np.full(pad, -np.inf)]).reshape(nb, b)
    base = np.arange(nb) * b
    idx = np.unique(np.concatenate([base + np.argmin(lo, axis=1), base + np.argmax(hi, axis=1), [n - 1]]))
    idx = idx[idx < n]
    return t[idx], y[idx]


def _has(log: Mapping[str, np.ndarray], *names: str) -> bool:
    """All columns present with at least one finite value."""
    for name in names:
        a = log.get(name)
        if a is None or a.size == 0 or not np.isfinite(a).any():
            return False
    return True


def _arr(log: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return np.asarray(log[name], dtype=float)


def _plot(ax: Any, t: np.ndarray, y: np.ndarray, style: Mapping[str, Any], label: str | None = None) -> None:
    td, yd = decimate(t, y)
    ax.plot(td, yd, label=label, **style)


def _finish(ax: Any, ylabel: str, legend: bool = False) -> None:
    ax.set_ylabel(ylabel)
    spec = ax.get_subplotspec()
    if spec is None or spec.is_last_row():  # one time label per column: text layout is the slow part
        ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(fontsize="small", loc=LEGEND_LOC)


def _new_figure(rows: int, cols: int, title: str, width: float | None = None) -> tuple[Figure, np.ndarray]:
    """A figure of rows x cols panels titled ``title``: one laid out ahead (``_prebuild_steps``) if there is one."""
    size = (width or 4.2 * cols, 2.9 * rows + 0.5)
    pool = _PREBUILT.get((rows, cols, size))
    fig, axes = pool.pop(0) if pool else _layout(rows, cols, size)
    fig.suptitle(title)
    return fig, axes


# Figures laid out ahead of time by an early worker while it waits for the run's log (EarlyFigureWorkers):
# (rows, cols, size) -> [(figure, axes)], each with its panels' ticks made (_prebuild_steps). Empty elsewhere.
_PREBUILT: dict[tuple[int, int, tuple[float, float]], list[tuple[Any, np.ndarray]]] = {}
# The panels' major ticks made ahead, (x, y): the paper run's panels draw 5 and 3-7. A tick is ~0.5 ms
# (three lines, two texts), a panel ~3 ms: a quarter of the figures' CPU, moved before the log is there.
PREBUILD_TICKS = (5, 7)
# What the figures of a paper run need (FIGURES): the 2 x 4 motor figures first (the dearest, which each
# worker starts with), then the 2 x 3 ones; every worker gets its own copy of each.
PREBUILD_SHAPES = ((2, 4), (2, 4), (2, 3), (2, 3), (2, 3), (2, 3), (1, 3))


def _prebuild_steps(shapes: Sequence[tuple[int, int]] = PREBUILD_SHAPES) -> Iterator[None]:
    """Lay out the figures of ``shapes`` into ``_PREBUILT``, a step (~3-5 ms: a panel, or its ticks) per item.

    A prebuilt figure draws the same PNG bytes as a fresh one (tests/test_figures_fast.py): it is the
    state of ``_layout`` with some ticks made earlier than the axis would make them, from the same
    properties (the axis copies its first tick into each new one, and later tick settings reach all).
    """
    for rows, cols in shapes:
        size = (4.2 * cols, 2.9 * rows + 0.5)
        made: list[tuple[Figure, np.ndarray]] = []
        yield from _layout_steps(rows, cols, size, made)
        _PREBUILT.setdefault((rows, cols, size), []).append(made[0])
        for a in made[0][1].flat:
            a.xaxis.get_major_ticks(PREBUILD_TICKS[0])
            a.yaxis.get_major_ticks(PREBUILD_TICKS[1])
            yield None


def _layout(rows: int, cols: int, size: tuple[float, float]) -> tuple[Figure, np.ndarray]:
    """The untitled figure of ``_new_figure``: panels, their tick locators and the fixed margins."""
    made: list[tuple[Figure, np.ndarray]] = []
    for _ in _layout_steps(rows, cols, size, made):
        pass
    return made[0]


def _layout_steps(rows: int, cols: int, size: tuple[float, float],
                  made: list[tuple[Figure, np.ndarray]]) -> Iterator[None]:
    """``_layout`` a panel a step (what ``Figure.subplots`` does, unshared), appended to ``made`` at the end."""
    fig = _canvas(size)
    grid = fig.add_gridspec(rows, cols)
    axes = np.empty((rows, cols), dtype=object)
    for r in range(rows):
        for c in range(cols):
            a = fig.add_subplot(grid[r, c])
            a.xaxis.set_major_locator(_in_view_locator())
            a.yaxis.set_major_locator(_in_view_locator())
            axes[r, c] = a
            yield None
    # Fixed margins, not constrained layout: the layout solver cost ~40 % of the drawing time.
    top = 1.0 - 0.55 / (2.9 * rows + 0.5)
    fig.subplots_adjust(left=0.08 if cols > 1 else 0.1, right=0.98, bottom=0.55 / (2.9 * rows + 0.5) + 0.04,
                        top=top - 0.02, wspace=0.38, hspace=0.42)
    made.append((fig, axes))


def _bottom_time_labels_only(fig: Figure) -> None:
    """Hide the x tick numbers of a panel when the panel at the bottom of its column shows the same
    x range (the time axis of every paper figure): one row of numbers per column, as on shared axes,
    and ~5 % less drawing (tick labels are text, the slow part)."""
    bottom: dict[int, Any] = {}
    for a in fig.axes:
        spec = a.get_subplotspec() if hasattr(a, "get_subplotspec") else None
        if spec is not None and spec.is_last_row() and a.get_visible() and a.axison and a.name == "rectilinear":
            bottom[spec.colspan.start] = a
    for a in fig.axes:
        spec = a.get_subplotspec() if hasattr(a, "get_subplotspec") else None
        if spec is None or spec.is_last_row() or a.name != "rectilinear":
            continue
        b = bottom.get(spec.colspan.start)
        if b is not None and b.get_xlim() == a.get_xlim() and b.get_xscale() == a.get_xscale():
            a.tick_params(axis="x", labelbottom=False)


def _save(fig: Figure, out_dir: Path, name: str) -> str:
    filename = f"{name}.png"
    _bottom_time_labels_only(fig)
    # zlib level 1: a third of the encoding time of the default 6, for PNGs ~15 % larger.
    fig.savefig(out_dir / filename, dpi=DPI, pil_kwargs={"compress_level": 1})
    return filename


def _motors(log: Mapping[str, np.ndarray], fmt: str) -> list[int]:
    out, i = [], 1
    while fmt.format(i) in log:
        out.append(i)
        i += 1
    return out


def _find(names: Iterable[str], *candidates: str) -> str | None:
    s = set(names)
    for c in candidates:
        if c in s:
            return c
    return None


def _e2_name(names: Iterable[str], ch: str) -> str | None:
    """The controller's second-error column of channel ``ch``, if logged."""
    return _find(names, f"e2_{ch}", f"e_{ch}2", f"e{ch}2")


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# ----------------------------------------------------------------------------- figures

FigFn = Callable[[Mapping[str, np.ndarray], Path, Sequence[str]], FigureResult]


def _fig04_wind(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    key, title = "fig04_wind", "Fig. 4: wind forces and torques"
    if not _has(log, "t_s", "wind_Fx_N", "wind_Fy_N"):
        return FigureResult(key, title, None, "wind force columns absent")
    t = _arr(log, "t_s")
    has_v = _has(log, "wind_vx_m_s", "wind_vy_m_s", "wind_vz_m_s")
    fig, ax = _new_figure(1, 3 if has_v else 2, title)
    a = ax[0]
    _plot(a[0], t, _arr(log, "wind_Fx_N"), {"color": "red"}, "Fx")
    _plot(a[0], t, _arr(log, "wind_Fy_N"), {"color": "blue"}, "Fy")
    if _has(log, "wind_Fz_N"):
        _plot(a[0], t, _arr(log, "wind_Fz_N"), {"color": "gray", "linestyle": ":"}, "Fz")
    _finish(a[0], "force [N] (world)", legend=True)
    a[0].set_title("(a) external forces")
    for col, color, lab in (("wind_Tx_N_m", "red", "Tφ"), ("wind_Ty_N_m", "blue", "Tθ"),
                            ("wind_Tz_N_m", "green", "Tψ")):
        if _has(log, col):
            _plot(a[1], t, _arr(log, col), {"color": color}, lab)
    _finish(a[1], "torque [N m] (body)", legend=True)
    a[1].set_title("(b) external torques")
    if has_v:
        for col, color, lab in (("wind_vx_m_s", "red", "vw,x"), ("wind_vy_m_s", "blue", "vw,y"),
                                ("wind_vz_m_s", "green", "vw,z")):
            _plot(a[2], t, _arr(log, col), {"color": color}, lab)
        _finish(a[2], "wind velocity [m/s]", legend=True)
        a[2].set_title("(c) wind velocity")
    return FigureResult(key, title, _save(fig, out, key))


def _fig05_trajectory(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    key, title = "fig05_trajectory_3d", "Fig. 5: 3D trajectory"
    if not _has(log, "x_m", "y_m", "z_m"):
        return FigureResult(key, title, None, "position columns absent")
    fig = _canvas((6.5, 6.0))
    ax = fig.add_subplot(projection="3d")
    x, y, z = _arr(log, "x_m"), _arr(log, "y_m"), _arr(log, "z_m")
    step = max(1, math.ceil(x.size / MAX_POINTS))  # a path, not a signal: striding is fine
    ax.plot(x[::step], y[::step], z[::step], color="black", linewidth=1.0, label="path")
    if _has(log, "x_ref_m", "y_ref_m", "z_ref_m"):
        xr, yr, zr = _arr(log, "x_ref_m"), _arr(log, "y_ref_m"), _arr(log, "z_ref_m")
        ax.plot(xr[::step], yr[::step], zr[::step], label="reference", **REF)
    ax.scatter([x[0]], [y[0]], [z[0]], color="green", s=60, label=f"start ({x[0]:.2f}, {y[0]:.2f}, {z[0]:.2f})")
    ax.scatter([x[-1]], [y[-1]], [z[-1]], color="red", s=60, label=f"end ({x[-1]:.2f}, {y[-1]:.2f}, {z[-1]:.2f})")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m] (up)")
    ax.legend(fontsize="small")
    fig.suptitle(title)
    return FigureResult(key, title, _save(fig, out, key))


def _position_figure(log: Mapping[str, np.ndarray], out: Path, key: str, title: str, missing: str,
                     panel_titles: bool) -> FigureResult:
    """(a-c) x, y, z against their references, (d-f) the tracking errors: paper Figs. 6 and 15."""
    need = [f"{a}_m" for a in AXES] + [f"{a}_ref_m" for a in AXES]
    if not _has(log, "t_s", *need):
        return FigureResult(key, title, None, missing)
    t = _arr(log, "t_s")
    fig, ax = _new_figure(2, 3, title)
    for j, a in enumerate(AXES):
        p, r = _arr(log, f"{a}_m"), _arr(log, f"{a}_ref_m")
        _plot(ax[0, j], t, p, MEAS, f"{a}₁")
        _plot(ax[0, j], t, r, REF, f"{a}₁,ref")
        _finish(ax[0, j], f"{a} [m]", legend=True)
        e = _arr(log, f"e{a}_m") if _has(log, f"e{a}_m") else p - r
        _plot(ax[1, j], t, e, MEAS)
        _finish(ax[1, j], f"e{a} [m]")
        if panel_titles:
            ax[0, j].set_title(f"({'abc'[j]}) position {a}")
            ax[1, j].set_title(f"({'def'[j]}) e{a} = {a}₁ {MINUS} {a}₁,ref")
    return FigureResult(key, title, _save(fig, out, key))


def _fig06_position(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    return _position_figure(log, out, "fig06_position", "Fig. 6: position, reference and tracking error",
                            "position/reference columns absent", panel_titles=False)


def _fig07_velocity(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    key, title = "fig07_velocity", "Fig. 7: linear velocity and second error"
    vel = [f"v{a}_m_s" for a in AXES]
    if not _has(log, "t_s", *vel):
        return FigureResult(key, title, None, "velocity columns absent")
    t = _arr(log, "t_s")
    e2 = [_e2_name(tel, a) for a in AXES]
    if all(n is not None and _has(log, n) for n in e2):
        mode, note = "e2", None
    elif _has(log, *[f"v{a}_ref_m_s" for a in AXES]):
        mode, note = "vref", "controller e2 columns absent: errors drawn as v - v_ref"
    else:
        mode, note = "none", "second-error columns and velocity references absent: errors not drawn"
    fig, ax = _new_figure(2, 3, title)
    for j, a in enumerate(AXES):
        v = _arr(log, f"v{a}_m_s")
        _plot(ax[0, j], t, v, MEAS, f"{a}₂")
        if _has(log, f"v{a}_ref_m_s"):
            _plot(ax[0, j], t, _arr(log, f"v{a}_ref_m_s"), REF, f"{a}₂,ref")
        _finish(ax[0, j], f"v{a} [m/s]", legend=True)
        if mode == "e2":
            _plot(ax[1, j], t, _arr(log, e2[j]), MEAS)  # type: ignore[arg-type]
            _finish(ax[1, j], f"e{a}₂ = {a}₂ {MINUS} {a}₂,d [m/s]")
        elif mode == "vref":
            _plot(ax[1, j], t, v - _arr(log, f"v{a}_ref_m_s"), MEAS)
            _finish(ax[1, j], f"v{a} {MINUS} v{a},ref [m/s]")
        else:
            ax[1, j].set_axis_off()
    return FigureResult(key, title, _save(fig, out, key), note)


def _fig08_attitude(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    key, title = "fig08_attitude", "Fig. 8: attitude and first error"
    if not _has(log, "t_s", "phi_rad", "theta_rad", "psi_rad"):
        return FigureResult(key, title, None, "attitude columns absent")
    t = _arr(log, "t_s")
    # phi_d/theta_d may be NaN in the standard columns and logged by the controller as ctl_* instead.
    refs = {}
    for c, col in (("phi", "phi_d_rad"), ("theta", "theta_d_rad"), ("psi", "psi_ref_rad")):
        refs[c] = next((n for n in (col, f"ctl_{col}") if _has(log, n)), col)
    missing = [refs[c] for c in ATT if not _has(log, refs[c])]
    fig, ax = _new_figure(2, 3, title)
    for j, c in enumerate(ATT):
        a = _arr(log, f"{c}_rad")
        s = ATT_SYM[c]
        _plot(ax[0, j], t, np.degrees(a), MEAS, f"{s}₁")
        if _has(log, refs[c]):
            d = _arr(log, refs[c])
            _plot(ax[0, j], t, np.degrees(d), REF, f"{s}₁,{'ref' if c == 'psi' else 'd'}")
            if c == "psi":  # equations.md section 5: e_psi1 = psi - psi_ref (wrapped)
                _plot(ax[1, j], t, _wrap(a - d), MEAS)
                _finish(ax[1, j], f"eψ₁ = ψ₁ {MINUS} ψref [rad]")
            else:  # e_k1 = sin k_1 - sin k_d
                _plot(ax[1, j], t, np.sin(a) - np.sin(d), MEAS)
                _finish(ax[1, j], f"e{s}₁ = sin {s}₁ {MINUS} sin {s}d")
        else:
            ax[1, j].set_axis_off()
        _finish(ax[0, j], f"{c} [deg]", legend=True)
    note = f"reference columns absent: {', '.join(missing)}" if missing else None
    return FigureResult(key, title, _save(fig, out, key), note)


def _fig09_rates(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    key, title = "fig09_rates", "Fig. 9: body rates and second attitude error"
    if not _has(log, "t_s", "p_rad_s", "q_rad_s", "r_rad_s"):
        return FigureResult(key, title, None, "body-rate columns absent")
    t = _arr(log, "t_s")
    e2 = [_e2_name(tel, c) for c in ATT]
    use_e2 = all(n is not None and _has(log, n) for n in e2)
    fig, ax = _new_figure(2 if use_e2 else 1, 3, title)
    for j, (c, col) in enumerate(zip(ATT, ("p_rad_s", "q_rad_s", "r_rad_s"))):
        s = ATT_SYM[c]
        _plot(ax[0, j], t, _arr(log, col), MEAS, f"{s}₂ ({col[0]})")
        _finish(ax[0, j], f"{col[0]} [rad/s]", legend=True)
        if use_e2:
            _plot(ax[1, j], t, _arr(log, e2[j]), MEAS)  # type: ignore[arg-type]
            _finish(ax[1, j], f"e{s}₂ = {s}₂ {MINUS} {s}₂,d [rad/s]")
    note = None if use_e2 else "controller e2 columns of the attitude channels absent: errors not drawn"
    return FigureResult(key, title, _save(fig, out, key), note)


def _motor_pair_figure(log: Mapping[str, np.ndarray], out: Path, key: str, title: str, meas_fmt: str,
                       ref_fmt: str, sym: str, unit: str) -> FigureResult:
    idx = [i for i in _motors(log, meas_fmt) if _has(log, meas_fmt.format(i))]
    if not idx or not _has(log, "t_s"):
        return FigureResult(key, title, None, f"columns {meas_fmt.format(1)}.. absent")
    t = _arr(log, "t_s")
    with_ref = all(_has(log, ref_fmt.format(i)) for i in idx)
    fig, ax = _new_figure(2 if with_ref else 1, len(idx), title)
    for j, i in enumerate(idx):
        y = _arr(log, meas_fmt.format(i))
        _plot(ax[0, j], t, y, MEAS, f"{sym}{str(i).translate(SUB)}")
        if with_ref:
            r = _arr(log, ref_fmt.format(i))
            _plot(ax[0, j], t, r, REF, f"{sym}{str(i).translate(SUB)},ref")
            _plot(ax[1, j], t, y - r, MEAS)
            _finish(ax[1, j], f"e{sym}{str(i).translate(SUB)} [{unit}]")
        _finish(ax[0, j], f"{sym}{str(i).translate(SUB)} [{unit}]", legend=True)
    note = None if with_ref else f"reference columns {ref_fmt.format(1)}.. absent or NaN: errors not drawn"
    return FigureResult(key, title, _save(fig, out, key), note)


def _fig10_motor_speed(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    return _motor_pair_figure(log, out, "fig10_motor_speed", "Fig. 10: rotor speed and reference",
                              "omega_{}_rad_s", "omega_ref_{}_rad_s", "ω", "rad/s")


def _fig11_current(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    return _motor_pair_figure(log, out, "fig11_current", "Fig. 11: motor current and reference",
                              "current_{}_A", "current_ref_{}_A", "i", "A")


def _estimator_figure(log: Mapping[str, np.ndarray], out: Path, key: str, title: str,
                      chans: Sequence[str], xi1: Sequence[str], xi2: Sequence[str],
                      err: Sequence[np.ndarray | None], err_label: Sequence[str],
                      delta: Sequence[str | None], labels: Sequence[str]) -> FigureResult:
    t = _arr(log, "t_s")
    fig, ax = _new_figure(2, len(chans), title)
    notes: list[str] = []
    for j in range(len(chans)):
        _plot(ax[0, j], t, _arr(log, xi1[j]), MEAS, f"ξ{labels[j]},1")
        if err[j] is not None:
            _plot(ax[0, j], t, err[j], REF, err_label[j])  # type: ignore[arg-type]
        _finish(ax[0, j], chans[j], legend=True)
        _plot(ax[1, j], t, _arr(log, xi2[j]), MEAS, f"ξ{labels[j]},2")
        d = delta[j]
        if d is not None and _has(log, d):
            _plot(ax[1, j], t, _arr(log, d), REF, f"δ{labels[j]} (true)")
        _finish(ax[1, j], chans[j], legend=True)
    if any(e is None for e in err):
        notes.append("tracked error not logged for: " + ", ".join(c for c, e in zip(chans, err) if e is None))
    if any(d is None or not _has(log, d) for d in delta):
        notes.append("true variation not logged for: "
                     + ", ".join(c for c, d in zip(chans, delta) if d is None or not _has(log, d)))
    return FigureResult(key, title, _save(fig, out, key), "; ".join(notes) or None)


def _outer_estimators(chs: Sequence[str], key: str, title: str) -> FigFn:
    def fn(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
        names = set(tel)
        if not _has(log, "t_s") or not all(f"xi1_{c}" in names and f"xi2_{c}" in names
                                           and _has(log, f"xi1_{c}", f"xi2_{c}") for c in chs):
            return FigureResult(key, title, None,
                                "estimator columns " + ", ".join(f"xi1_{c}/xi2_{c}" for c in chs) + " absent")
        err: list[np.ndarray | None] = []
        for c in chs:
            n = _e2_name(names, c)
            err.append(_arr(log, n) if n is not None and _has(log, n) else None)
        labels = [ATT_SYM.get(c, c) for c in chs]
        return _estimator_figure(log, out, key, title, chs, [f"xi1_{c}" for c in chs],
                                 [f"xi2_{c}" for c in chs], err,
                                 [f"e{lab}₂" for lab in labels],
                                 [f"delta_{c}" for c in chs], labels)
    return fn


def _motor_estimators(key: str, title: str, xi1_fmt: str, xi2_fmt: str, delta_fmt: str,
                      meas_fmt: str, ref_fmt: str, err_fmt: str, sym: str) -> FigFn:
    def fn(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
        idx = _motors(log, xi1_fmt)
        if not idx or not _has(log, "t_s") or not all(_has(log, xi1_fmt.format(i), xi2_fmt.format(i)) for i in idx):
            return FigureResult(key, title, None, f"motor estimator columns {xi1_fmt.format(1)}.. absent")
        err: list[np.ndarray | None] = []
        for i in idx:
            m, r, logged = meas_fmt.format(i), ref_fmt.format(i), err_fmt.format(i)
            if _has(log, logged):  # the error the ESC law itself saw, when the runner logs it
                err.append(_arr(log, logged))
            else:
                err.append(_arr(log, m) - _arr(log, r) if _has(log, m, r) else None)
        return _estimator_figure(log, out, key, title, [f"motor {i}" for i in idx],
                                 [xi1_fmt.format(i) for i in idx], [xi2_fmt.format(i) for i in idx], err,
                                 [f"e{sym},{i}" for i in idx], [delta_fmt.format(i) for i in idx],
                                 [f"{sym},{i}" for i in idx])
    return fn


FIGURES: tuple[tuple[str, FigFn], ...] = (
    ("fig04_wind", _fig04_wind),
    ("fig05_trajectory_3d", _fig05_trajectory),
    ("fig06_position", _fig06_position),
    ("fig07_velocity", _fig07_velocity),
    ("fig08_attitude", _fig08_attitude),
    ("fig09_rates", _fig09_rates),
    ("fig10_motor_speed", _fig10_motor_speed),
    ("fig11_current", _fig11_current),
    ("fig12_estimators",
     _outer_estimators(AXES, "fig12_estimators", "Fig. 12: position-channel estimators")),
    ("fig12b_estimators_attitude",
     _outer_estimators(ATT, "fig12b_estimators_attitude", "Fig. 12b: attitude-channel estimators")),
    ("fig13_motor_speed_estimators",
     _motor_estimators("fig13_motor_speed_estimators", "Fig. 13: speed-loop estimators",
                       "xi_omega1_{}", "xi_omega2_{}", "delta_omega_{}", "omega_{}_rad_s", "omega_ref_{}_rad_s",
                       "e_omega_{}", "ω")),
    ("fig14_current_estimators",
     _motor_estimators("fig14_current_estimators", "Fig. 14: current-loop estimators",
                       "xi_i1_{}", "xi_i2_{}", "delta_i_{}", "current_{}_A", "current_ref_{}_A",
                       "e_i_{}", "i")),
)
FIGURE_KEYS: tuple[str, ...] = tuple(k for k, _ in FIGURES)


def write_plots(log: Mapping[str, np.ndarray], out_dir: str | os.PathLike[str],
                telemetry_columns: Sequence[str] = (), *,
                only: Iterable[str] | None = None, workers: int | None = None) -> list[FigureResult]:
    """Draw the paper's Figures 4-14 from a log into ``out_dir`` (PNG); one result per figure.

    ``telemetry_columns`` are the controller's telemetry names (where e2/xi
    columns are looked up); empty means "look in every log column". ``only``
    restricts drawing to those keys of ``FIGURE_KEYS`` (about 0.3 s per figure).

    ``workers``: processes drawing at once (default: the usable cores). Drawing is
    matplotlib's CPU time, figure by figure, so the figures are shared out over
    forked children, which inherit the log (nothing is copied or pickled); the
    PNGs are the same bytes as drawn in one process. Only where fork is safe:
    on a platform with fork and while this process runs no other thread
    (a lock held by another thread at the fork would be held forever in the
    child); otherwise, and for ``workers=1``, they are drawn here one by one.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tel = tuple(telemetry_columns) if telemetry_columns else tuple(log)
    wanted = None if only is None else set(only)
    if wanted is not None and not wanted <= set(FIGURE_KEYS):
        raise ValueError(f"write_plots: unknown figure keys {sorted(wanted - set(FIGURE_KEYS))}")
    jobs = [(k, fn) for k, fn in FIGURES if wanted is None or k in wanted]
    n = min(len(jobs), workers if workers is not None else _usable_cores())
    if n > 1 and _fork_is_safe():
        _import_matplotlib()
        return _draw_forked(jobs, log, out, tel, n)
    return [_draw_one(key, fn, log, out, tel) for key, fn in jobs]


def _draw_one(key: str, fn: FigFn, log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    try:
        return fn(log, out, tel)
    except Exception as exc:  # a broken figure must not lose the report; it says so
        return FigureResult(key, key, None, f"plot failed: {exc!r}")


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _fork_is_safe() -> bool:
    import multiprocessing
    import threading

    return "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1


_FORKED: tuple[Any, ...] | None = None  # (jobs, log, out, tel) for the forked children, set only while drawing


def _worker_init() -> None:
    """A drawing child collects no garbage: a figure is ~10 MB of reference cycles that only the
    collector would free, and the child is ended (not exited) after its share of one
    ``write_plots`` call (at most the 12 figures, ~120 MB), so collecting them, and scanning the
    heap it inherited, is ~10-15 % of its CPU spent for nothing (the paper run's figures: 3.25 ->
    2.78 s of children CPU with the in-view ticks)."""
    import gc

    gc.disable()


def _draw_job(i: int) -> FigureResult:
    assert _FORKED is not None
    jobs, log, out, tel = _FORKED
    key, fn = jobs[i]
    return _draw_one(key, fn, log, out, tel)


def _draw_forked(jobs: list[tuple[str, FigFn]], log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str],
                 n: int) -> list[FigureResult]:
    import multiprocessing

    global _FORKED
    _FORKED = (jobs, log, out, tel)
    try:
        with multiprocessing.get_context("fork").Pool(n, initializer=_worker_init) as pool:
            # one figure a task, dearest first, so that the workers finish together; results in FIGURES order
            order = sorted(range(len(jobs)), key=lambda i: -_FIGURE_COST.get(jobs[i][0], 1.0))
            got = dict(zip(order, pool.map(_draw_job, order, chunksize=1)))
    except (OSError, multiprocessing.ProcessError):  # cannot fork here: draw in this process
        return [_draw_one(key, fn, log, out, tel) for key, fn in jobs]
    finally:
        _FORKED = None
    return [got[i] for i in range(len(jobs))]


# Relative drawing time of each figure (measured, paper run), for the order in which workers take them.
_FIGURE_COST = {"fig13_motor_speed_estimators": 4.8, "fig11_current": 4.5, "fig14_current_estimators": 3.6,
                "fig10_motor_speed": 3.7, "fig12_estimators": 3.2, "fig12b_estimators_attitude": 3.1,
                "fig08_attitude": 3.0, "fig07_velocity": 2.9, "fig09_rates": 2.9, "fig06_position": 2.7,
                "fig04_wind": 2.3, "fig05_trajectory_3d": 0.9}


# ----------------------------------------------------------------------------- drawing workers started early

class EarlyFigureWorkers:
    """Drawing processes forked before a run's loop, warmed while the other core would idle.

    ``start()`` forks one child at the start of ``run_inprocess``: it imports matplotlib, draws a
    throwaway figure (fonts, the Agg renderer: ~0.35 s that would otherwise come after the loop), and
    lays out the figures' panels and ticks ahead (``_prebuild_steps``: ~0.35 s, a quarter of their
    drawing) until the log is there, then forks its siblings (one process per usable core, all warm,
    each with a copy of those layouts) and every one waits. ``draw()`` sends them the log's path; each
    maps ``log.f64`` itself (``_MappedLog``) and takes figures one at a time, dearest first, from a
    shared pipe (one byte a figure), so they finish together. A
    figure that fails says so in its result, as in ``write_plots``; a figure whose worker died is
    drawn again by ``write_plots`` here. The workers end when the parent closes its pipes (``close``,
    also on any error) and, on Linux, when the parent dies (PR_SET_PDEATHSIG): none is left behind.
    """

    def __init__(self, pid: int, n: int, ctl_w: list[int], task_w: int, res_r: list[int]) -> None:
        self.pid, self.n = pid, n
        self._ctl_w, self._task_w, self._res_r = ctl_w, task_w, res_r

    @classmethod
    def start(cls, workers: int | None = None) -> EarlyFigureWorkers | None:
        """Fork the workers (default: one per usable core); None where that is not worth it or not safe."""
        n = min(len(FIGURES), workers if workers is not None else _usable_cores())
        if n < 2 or not _fork_is_safe():
            return None
        ctl = [os.pipe() for _ in range(n)]
        res = [os.pipe() for _ in range(n)]
        task_r, task_w = os.pipe()
        try:
            pid = os.fork()
        except OSError:
            for fd in [task_r, task_w] + [f for p in ctl + res for f in p]:
                os.close(fd)
            return None
        if pid == 0:  # the first worker: never returns into the caller's stack
            code = 1
            try:
                for fd in [task_w] + [w for _, w in ctl] + [r for r, _ in res]:
                    os.close(fd)
                code = _early_worker_main([r for r, _ in ctl], task_r, [w for _, w in res])
            finally:
                os._exit(code)
        for fd in [task_r] + [r for r, _ in ctl] + [w for _, w in res]:
            os.close(fd)
        return cls(pid, n, [w for _, w in ctl], task_w, [r for r, _ in res])

    def draw(self, log_path: Path, out: Path, tel: Sequence[str],
             only: Iterable[str] | None = None) -> list[FigureResult]:
        """The figures of ``write_plots(read_log(log_path), out, tel, only=only)``, drawn by the workers."""
        import pickle

        out.mkdir(parents=True, exist_ok=True)
        jobs = [k for k, _ in FIGURES if only is None or k in set(only)]
        index = {k: i for i, (k, _) in enumerate(FIGURES)}
        got: dict[str, FigureResult] = {}
        try:
            msg = pickle.dumps((str(log_path), str(out), tuple(tel)))
            for fd in self._ctl_w:
                _write_all(fd, len(msg).to_bytes(8, "little") + msg)
            order = sorted(jobs, key=lambda k: -_FIGURE_COST.get(k, 1.0))
            _write_all(self._task_w, bytes(index[k] for k in order))
        except OSError:  # a worker is gone: what the others drew is kept, the rest is drawn below
            pass
        finally:
            self._close_writers()
        for fd in self._res_r:
            for f in _read_results(fd):
                got[f.key] = f
        self.close()
        missing = [k for k in jobs if k not in got]
        if missing:  # a worker died (killed, out of memory): draw its figures here, in this process
            from .logging import read_log

            for f in write_plots(read_log(log_path), out, tel, only=missing, workers=1):
                got[f.key] = f
        return [got[k] for k in jobs]

    def _close_writers(self) -> None:
        for fd in self._ctl_w + [self._task_w]:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._ctl_w, self._task_w = [], -1

    def close(self) -> None:
        """End the workers (they see their pipes close) and reap the first one; idempotent."""
        self._close_writers()
        for fd in self._res_r:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._res_r = []
        if self.pid:
            with contextlib.suppress(ChildProcessError, OSError):
                os.waitpid(self.pid, 0)
            self.pid = 0


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _read_exact(fd: int, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def _read_results(fd: int) -> list[FigureResult]:
    """The FigureResults a worker sent (length-prefixed pickles) until it closed its pipe or died."""
    import pickle

    out: list[FigureResult] = []
    with contextlib.suppress(OSError, pickle.UnpicklingError, EOFError):
        while (head := _read_exact(fd, 8)) is not None:
            body = _read_exact(fd, int.from_bytes(head, "little"))
            if body is None:
                break
            out.append(pickle.loads(body))
    return out


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the one that forked it ends (belt and braces beside the pipes)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it closes the pipes
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _warm_up() -> None:
    """Draw and encode one small throwaway figure: loads the fonts and builds the renderer's caches."""
    fig, ax = _new_figure(1, 2, f"warm-up x₁ {MINUS} x₁,ref")
    for a in ax.flat:
        a.plot([0.0, 1.0], [0.0, 1.0], label="ξφ,1 δθ eψ₂ ω₁", **MEAS)
        _finish(a, "ex₂ [m]", legend=True)
    fig.savefig(io.BytesIO(), dpi=DPI, format="png", pil_kwargs={"compress_level": 1})


class _MappedLog(Mapping[str, np.ndarray]):
    """``read_log(path)`` as an early worker needs it: the file mapped, a column copied out at its first use.

    Reading the whole log (24 MB for the paper run) into fresh memory cost each worker 0.02-0.28 s (the
    most on a loaded machine), mapping it and copying out what the figures use (half of the columns)
    0.01-0.03 s: the mapped file is the page cache the parent has just written. Same values, same PNG
    bytes (tests/test_figures_fast.py).
    """

    def __init__(self, path: Path) -> None:
        from .logging import DTYPE, read_columns

        cols = read_columns(path)
        n_rows = os.stat(path).st_size // (DTYPE.itemsize * len(cols))  # a trailing partial row is dropped
        self._rows = np.memmap(path, dtype=DTYPE, mode="r", shape=(n_rows, len(cols)))
        self._index = {c: j for j, c in enumerate(cols)}
        self._got: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        got = self._got.get(name)
        if got is None:
            got = self._got[name] = np.array(self._rows[:, self._index[name]], dtype=np.float64)
        return got

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self) -> Iterator[str]:
        return iter(self._index)

    def __len__(self) -> int:
        return len(self._index)


def _readable(fd: int) -> bool:
    """Something (or the end) waits on ``fd``: read now, it will not block."""
    import select

    return bool(select.select([fd], [], [], 0.0)[0])


def _early_worker_main(ctl_r: list[int], task_r: int, res_w: list[int]) -> int:
    """The first worker: warm up, lay out figures ahead, fork the others, then each draws what it takes
    from the task pipe."""
    import gc
    import pickle

    _die_with_parent()
    parent = os.getppid()
    # As _worker_init: the figures' reference cycles (the warm-up's, those laid out ahead, those drawn) die
    # with the process; collecting them costs ~10 % of its CPU and would stall a step laid out ahead ~50 ms.
    gc.disable()
    _import_matplotlib()
    _warm_up()
    # While the run's loop goes on, lay out the figures ahead (their panels and ticks, a quarter of the
    # drawing), a step at a time until the parent sends the log; the siblings forked below inherit them.
    for _ in _prebuild_steps():
        if _readable(ctl_r[0]):
            break
    me = 0
    kids: list[int] = []
    for i in range(1, len(ctl_r)):
        try:
            pid = os.fork()
        except OSError:
            break
        if pid == 0:
            me, kids = i, []
            _die_with_parent()  # with the first worker, which waits for its siblings before it ends
            break
        kids.append(pid)
    for i in range(len(ctl_r)):
        if i != me:
            os.close(ctl_r[i])
            os.close(res_w[i])
    if me == 0 and os.getppid() != parent:
        return 1  # the run ended while warming up
    head = _read_exact(ctl_r[me], 8)
    body = _read_exact(ctl_r[me], int.from_bytes(head, "little")) if head is not None else None
    if body is not None:  # else the run ended without figures: nothing to draw
        from .logging import read_log

        log_path, out, tel = pickle.loads(body)
        try:
            log: Mapping[str, np.ndarray] = _MappedLog(Path(log_path))
        except (OSError, ValueError):  # e.g. an empty log, which cannot be mapped
            log = read_log(Path(log_path))
        while (b := os.read(task_r, 1)):
            key, fn = FIGURES[b[0]]
            msg = pickle.dumps(_draw_one(key, fn, log, Path(out), tel))
            _write_all(res_w[me], len(msg).to_bytes(8, "little") + msg)
    os.close(res_w[me])
    for pid in kids:
        with contextlib.suppress(ChildProcessError, OSError):
            os.waitpid(pid, 0)
    return 0


# ----------------------------------------------------------------------------- runs through MAVLink

# What the companion can fly on through MAVLink (ControllerConfig.state_source, bridge/scenario.py).
STATE_SOURCES: Mapping[str, str] = {
    "ekf2_vision": "PX4's EKF2 fusing the simulator's pose as vision",
    "ekf2": "PX4's EKF2 on GPS/baro/mag",
    "truth": "the simulator's truth passed on by the mock",
}
MAVLINK_MODES = ("mock", "px4")
RUN_FIGURE_KEYS = ("fig15_px4_position", "fig_estimate_vs_truth")
ESTIMATE = {"color": "tab:blue", "linewidth": 1.0}  # what the companion measured
PX4_LOG = {"color": "tab:orange", "linestyle": ":", "linewidth": 1.4}  # PX4's own log of the same estimate


def is_mavlink_run(summary: Mapping[str, Any]) -> bool:
    """The controller flew as a MAVLink companion (``--mode mock`` or ``px4``): it saw an estimate, not the truth."""
    return summary.get("mode") in MAVLINK_MODES


def is_px4_run(summary: Mapping[str, Any]) -> bool:
    """A run of the paper's Section 5.3 (scenario ``paper_px4*``) or any run through PX4 SITL."""
    return str(summary.get("scenario") or "").startswith("paper_px4") or summary.get("mode") == "px4"


def state_source(summary: Mapping[str, Any], out_dir: str | os.PathLike[str] | None = None) -> tuple[str | None, str]:
    """(state source, where it was read) of a run: ``summary["px4"]["state_source"]``, else the scenario's.

    The scenario is the resolved ``out_dir/scenario.yaml`` the chain flew, else
    ``summary["scenario_file"]``; a scenario without the key has the default
    "truth". (None, why) when neither says.
    """
    px4 = summary.get("px4")
    if isinstance(px4, Mapping) and px4.get("state_source"):
        return str(px4["state_source"]), "summary.json px4.state_source"
    candidates = [Path(out_dir) / "scenario.yaml"] if out_dir is not None else []
    if summary.get("scenario_file"):
        candidates.append(Path(str(summary["scenario_file"])))
    for path in candidates:
        try:
            doc = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError):
            continue
        ctl = doc.get("controller") if isinstance(doc, Mapping) else None
        if isinstance(ctl, Mapping) and ctl.get("state_source"):
            return str(ctl["state_source"]), f"{path.name} controller.state_source"
        if isinstance(doc, Mapping):
            return "truth", f"{path.name} (controller.state_source not set: the default)"
    return None, "neither summary.json nor the scenario says"


def describe_state_source(source: str | None, mode: Any) -> str:
    """One phrase: what ``source`` means for a run in ``mode``."""
    if source is None:
        return "not recorded"
    if source == "truth" and mode == "px4":  # PX4 has no truth pass-through (ControllerConfig docstring)
        return "truth requested, which PX4 cannot pass on: taken as ekf2 (EKF2 on GPS/baro/mag)"
    if source == "ekf2" and mode == "mock":
        return "the mock's EKF2-like estimate (the truth plus an EKF2-like estimate error)"
    return STATE_SOURCES.get(source, "unknown source")


@dataclass(frozen=True)
class EstimateComparison:
    """The companion's measured position against the truth, joined on the HIL clock.

    ``t_s``, ``estimate``, ``truth``: per companion sample its flight time [s],
    what it measured (offboard.f64, world z up) [m] and the truth at the HIL
    step of its ``time_usec`` [m], shape (n, 3). ``truth_t_s``/``truth_xyz``:
    every HIL step of the flight window (for the plot). ``offset_us``: autopilot
    clock minus simulator clock; ``flight_offset_s``: flight time minus
    autopilot time (t_s = time_usec * 1e-6 + flight_offset_s). ``rms_m``: RMS
    of estimate - truth per axis [m].
    """

    t_s: np.ndarray
    estimate: np.ndarray
    truth: np.ndarray
    truth_t_s: np.ndarray
    truth_xyz: np.ndarray
    offset_us: float
    flight_offset_s: float
    rms_m: Mapping[str, float]


def compare_estimate(comp: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray]) -> EstimateComparison | str:
    """Join offboard.f64 (``comp``) and sim_truth.f64 (``truth``) as ``_join_logs`` does; a reason string if not.

    Truth time = companion ``time_usec`` - the median autopilot clock offset
    (``bridge.mock_run.clock_offset_us``); each sample takes the last HIL step
    at or before that time, so the truth here is the truth of log.f64.
    """
    from .mock_run import clock_offset_us  # lazy: pulls in the runner, which only MAVLink runs need

    need_c = ("t_s", "time_usec", "x_m", "y_m", "z_m")
    need_t = ("time_usec", "x_m", "y_m", "z_m")
    if not _has(comp, *need_c):
        return "offboard.f64 lacks " + ", ".join(c for c in need_c if not _has(comp, c))
    if not _has(truth, *need_t):
        return "sim_truth.f64 lacks " + ", ".join(c for c in need_t if not _has(truth, c))
    offset = clock_offset_us(dict(truth))
    tt = _arr(truth, "time_usec")
    tc = _arr(comp, "time_usec")
    t_s = _arr(comp, "t_s")
    est = np.column_stack([_arr(comp, f"{a}_m") for a in AXES])
    tru_all = np.column_stack([_arr(truth, f"{a}_m") for a in AXES])
    j = np.searchsorted(tt, tc - offset, side="right") - 1
    step = float(np.median(np.diff(tt))) if tt.size > 1 else 0.0
    ok = (j >= 0) & (tc - offset <= tt[-1] + step) & np.isfinite(t_s) & np.isfinite(est).all(axis=1)
    if not ok.any():
        return (f"no companion sample falls in the truth's time range (clock offset {offset:.0f} us): "
                "the logs do not overlap")
    j = j[ok]
    est, t_s, tc = est[ok], t_s[ok], tc[ok]
    tru = tru_all[j]
    flight_offset_s = float(np.median(t_s - tc * 1e-6))
    t_truth = (tt + offset) * 1e-6 + flight_offset_s
    win = (t_truth >= t_s.min()) & (t_truth <= t_s.max())
    err = est - tru
    rms = {a: float(np.sqrt(np.nanmean(err[:, k] ** 2))) for k, a in enumerate(AXES)}
    return EstimateComparison(t_s, est, tru, t_truth[win], tru_all[win], offset, flight_offset_s, rms)


@dataclass(frozen=True)
class Px4Ulog:
    """PX4's own log (px4.ulg): its local position estimate and the setpoint it logged.

    ``t_us``: ``vehicle_local_position.timestamp_sample`` (``time_field``;
    ``timestamp`` when the sample time is not logged), PX4's clock [us], the
    clock of the companion's ``time_usec`` lockstep or not: PX4's ODOMETRY
    carries the sample time (in a nolockstep run the companion's samples equal
    the ulg's at ``timestamp_sample``; ``timestamp``, the publication, lags it
    by ~1.2 ms there, identical in lockstep); ``position_m``: that
    estimate in the internal world frame (x = y_ned, y = x_ned, z = -z_ned),
    shape (n, 3). ``setpoint_topic``: ``vehicle_rates_setpoint`` or
    ``vehicle_attitude_setpoint`` (None when neither was logged) with its
    fields in ``setpoint``. ``warning``: what pyulog printed while parsing
    (e.g. "File corruption detected"), empty when nothing.
    """

    path: str
    t_us: np.ndarray
    time_field: str
    position_m: np.ndarray
    setpoint_topic: str | None
    setpoint: Mapping[str, np.ndarray]
    warning: str = ""


def read_px4_ulog(path: str | os.PathLike[str]) -> Px4Ulog | str:
    """Read a px4.ulg with pyulog; a one-line reason string when pyulog is missing or the file is unreadable."""
    try:
        from pyulog import ULog
    except ImportError:
        return "pyulog is not installed (pip install 'pyulog>=1.0,<2')"
    topics = ["vehicle_local_position", "vehicle_rates_setpoint", "vehicle_attitude_setpoint"]
    chatter = io.StringIO()
    try:
        with contextlib.redirect_stdout(chatter):  # pyulog prints its corruption warnings
            ulog = ULog(os.fspath(path), topics)
        data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
        lp = data.get("vehicle_local_position")
        if lp is None or len(lp.get("timestamp", ())) == 0:
            return "no vehicle_local_position data in it" + (f" (pyulog: {_one_line(chatter.getvalue())})"
                                                            if chatter.getvalue().strip() else "")
        field = "timestamp_sample" if np.any(np.asarray(lp.get("timestamp_sample", ())) > 0) else "timestamp"
        t = np.asarray(lp[field], dtype=float)
        ned = [np.asarray(lp[k], dtype=float) for k in ("x", "y", "z")]
        pos = np.column_stack([ned[1], ned[0], -ned[2]])  # NED -> world x, y horizontal, z up
        sp_topic = next((k for k in topics[1:] if k in data and len(data[k].get("timestamp", ())) > 0), None)
        sp = {k: np.asarray(v, dtype=float) for k, v in data[sp_topic].items()} if sp_topic else {}
    except Exception as exc:  # any parse failure is one line in the report, never a traceback
        return f"{type(exc).__name__}: {_one_line(str(exc))}"
    return Px4Ulog(os.fspath(path), t, field, pos, sp_topic, sp, _one_line(chatter.getvalue()))


def _one_line(s: str, limit: int = 160) -> str:
    s = " ".join(s.split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _fig15_px4_position(log: Mapping[str, np.ndarray], out: Path, tel: Sequence[str]) -> FigureResult:
    """Paper Fig. 15 in a PX4 run's own report (draw_fig15, named for the run directory)."""
    return draw_fig15(log, out, through="PX4 SITL (paper Fig. 15)", key="fig15_px4_position")


def px4_log_error(cmp: EstimateComparison, ulog: Px4Ulog) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(flight time [s], PX4's logged position, it minus the truth), (n, 3) each, over the companion's window.

    PX4's clock is the companion's ``time_usec`` clock (lockstep or not), so
    the flight time is ``t_us * 1e-6 + flight_offset_s``; the truth is the HIL
    step at or before it, as for the companion's own samples.
    """
    t = ulog.t_us * 1e-6 + cmp.flight_offset_s
    win = (t >= cmp.t_s.min()) & (t <= cmp.t_s.max())
    t, pos = t[win], ulog.position_m[win]
    if not t.size or not cmp.truth_t_s.size:
        return t[:0], pos[:0], pos[:0]
    jj = np.clip(np.searchsorted(cmp.truth_t_s, t, side="right") - 1, 0, cmp.truth_t_s.size - 1)
    return t, pos, pos - cmp.truth_xyz[jj]


def _fig_estimate(cmp: EstimateComparison, ulog: Px4Ulog | None, source: str | None, out: Path,
                  note: str | None = None) -> FigureResult:
    key = "fig_estimate_vs_truth"
    title = f"State estimate vs truth: what the companion flew on ({source or 'source not recorded'})"
    fig, ax = _new_figure(2, 3, title)
    px4_t, px4_pos, px4_err = px4_log_error(cmp, ulog) if ulog is not None else (None, None, None)
    for k, a in enumerate(AXES):
        _plot(ax[0, k], cmp.truth_t_s, cmp.truth_xyz[:, k], MEAS, "truth")
        _plot(ax[0, k], cmp.t_s, cmp.estimate[:, k], ESTIMATE, "companion's estimate")
        if px4_t is not None and px4_t.size:
            _plot(ax[0, k], px4_t, px4_pos[:, k], PX4_LOG, "PX4 log (ulg)")  # type: ignore[index]
        _finish(ax[0, k], f"{a} [m]", legend=True)
        ax[0, k].set_title(f"({'abc'[k]}) {a}: estimate and truth")
        _plot(ax[1, k], cmp.t_s, cmp.estimate[:, k] - cmp.truth[:, k], ESTIMATE,
              f"companion (RMS {cmp.rms_m[a] * 1e3:.3g} mm)")
        if px4_t is not None and px4_t.size:
            _plot(ax[1, k], px4_t, px4_err[:, k], PX4_LOG, "PX4 log (ulg)")  # type: ignore[index]
        _finish(ax[1, k], f"estimate - truth, {a} [m]", legend=True)
        ax[1, k].set_title(f"({'def'[k]}) estimate error {a}")
    return FigureResult(key, title, _save(fig, out, key), note)


@dataclass(frozen=True)
class RunExtras:
    """What a run directory adds to its report: figures, metric rows and the "State estimate" section lines."""

    figures: tuple[FigureResult, ...]
    metrics: Mapping[str, float]
    lines: tuple[str, ...]


def _read_run_log(path: Path) -> dict[str, np.ndarray] | str:
    from .logging import read_log

    if not path.exists():
        return f"{path.name} absent"
    try:
        return read_log(path)
    except (OSError, ValueError) as exc:
        return f"{path.name} unreadable: {_one_line(str(exc))}"


def write_run_extras(out_dir: str | os.PathLike[str], summary: Mapping[str, Any],
                     log: Mapping[str, np.ndarray] | None = None, *, draw: bool = True,
                     run_logs: Mapping[str, Any] | None = None) -> RunExtras:
    """The figures and report lines a run directory adds beyond Figures 4-14 (nothing for an in-process run).

    - ``fig15_px4_position`` (paper Fig. 15) from log.f64 (or ``log``) when ``is_px4_run``;
    - for MAVLink runs (``is_mavlink_run``): the state source, and
      ``fig_estimate_vs_truth`` with the estimate error RMS per axis
      (``estimate_rms_error_<a>_m``) from offboard.f64 and sim_truth.f64 (or
      ``run_logs["offboard"]``/``["sim_truth"]``, already read), with
      PX4's logged estimate (px4.ulg, when present and readable) overlaid.
    ``draw=False``: the lines and metrics without the figures.
    Never raises on a missing or broken file: the lines say what was not done.
    """
    from .logging import LOG_FILE, OFFBOARD_FILE, TRUTH_FILE

    out = Path(out_dir)
    figures: list[FigureResult] = []
    metrics: dict[str, float] = {}
    lines: list[str] = []
    given = run_logs or {}
    if is_px4_run(summary) and draw:
        run_log = log if log is not None else _read_run_log(out / LOG_FILE)
        if isinstance(run_log, str):
            figures.append(FigureResult("fig15_px4_position", "Fig. 15: position and tracking error through "
                                        "PX4 SITL (paper Fig. 15)", None, run_log))
        else:
            figures.append(_guarded("fig15_px4_position", lambda: _fig15_px4_position(run_log, out, ())))
    if not is_mavlink_run(summary):
        return RunExtras(tuple(figures), metrics, tuple(lines))

    mode = summary.get("mode")
    source, origin = state_source(summary, out)
    lines += [f"The companion flew on **{_cell(source or 'n/a')}**: {describe_state_source(source, mode)} "
              f"(from {origin}).", ""]
    ulog: Px4Ulog | None = None
    ulg_path = out / "px4.ulg"
    if ulg_path.exists():
        got = read_px4_ulog(ulg_path)
        if isinstance(got, str):
            lines += [f"px4.ulg could not be read: {_cell(got)}.", ""]
        else:
            ulog = got
            sp = (f", {got.setpoint_topic} {len(got.setpoint.get('timestamp', ()))} samples"
                  if got.setpoint_topic else ", no rates/attitude setpoint logged")
            warn = f" (pyulog: {_cell(got.warning)})" if got.warning else ""
            lines += [f"px4.ulg was read: vehicle_local_position {got.t_us.size} samples (PX4's estimate, "
                      f"NED turned to the z-up world, on its {got.time_field}){sp}{warn}.", ""]
    elif mode == "px4":
        lines += ["px4.ulg: not in the run directory (PX4's own log not read).", ""]

    comp = given.get("offboard")
    comp = comp if comp is not None else _read_run_log(out / OFFBOARD_FILE)
    truth = given.get("sim_truth")
    truth = truth if truth is not None else _read_run_log(out / TRUTH_FILE)
    title = "State estimate vs truth"
    cmp = compare_estimate(comp, truth) if not isinstance(comp, str) and not isinstance(truth, str) else (
        "; ".join(s for s in (comp, truth) if isinstance(s, str)))
    if isinstance(cmp, str):
        lines += [f"Estimate vs truth not computed: {_cell(cmp)}.", ""]
        if draw:
            figures.append(FigureResult("fig_estimate_vs_truth", title, None, cmp))
        return RunExtras(tuple(figures), metrics, tuple(lines))
    for a in AXES:
        metrics[f"estimate_rms_error_{a}_m"] = cmp.rms_m[a]
    text = ", ".join(f"{a} {cmp.rms_m[a]:.4g} m" for a in AXES)
    lines += [f"Estimate error (the companion's measured position, offboard.f64, minus the truth, sim_truth.f64, "
              f"at the HIL step of each of its {cmp.t_s.size} samples; truth time = time_usec - "
              f"{cmp.offset_us:.0f} us): RMS {text}.", ""]
    if ulog is not None:
        px4_t, _, e = px4_log_error(cmp, ulog)
        if px4_t.size:
            text = ", ".join(f"{a} {math.sqrt(float(np.nanmean(e[:, k] ** 2))):.4g} m" for k, a in enumerate(AXES))
            lines += [f"PX4's logged estimate (px4.ulg) minus the truth over the same flight window: RMS {text} "
                      f"({px4_t.size} samples).", ""]
        else:
            lines += ["PX4's logged estimate does not overlap the companion's flight window: not compared.", ""]
    note = "PX4's own log not overlaid (no readable px4.ulg)" if ulog is None and mode == "px4" else None
    if draw:
        figures.append(_guarded("fig_estimate_vs_truth", lambda: _fig_estimate(cmp, ulog, source, out, note)))
    return RunExtras(tuple(figures), metrics, tuple(lines))


def _guarded(key: str, draw: Callable[[], FigureResult]) -> FigureResult:
    try:
        return draw()
    except Exception as exc:  # a broken figure must not lose the report; it says so
        return FigureResult(key, key, None, f"plot failed: {exc!r}")


# ----------------------------------------------------------------------------- markdown

def _unit(name: str) -> str:
    for suffix, unit in (("_rad_s2", "rad/s^2"), ("_A_s", "A/s"), ("_rad_s", "rad/s"), ("_pct", "%"), ("_deg", "deg"), ("_J", "J"), ("_A", "A"),
                         ("_s", "s"), ("_m", "m")):
        if name.endswith(suffix):
            return unit
    if name.startswith(("rms_error_", "final_error_")):
        return "m"
    if name.startswith("estimator_rms_error_"):
        ch = name.rsplit("_", 1)[-1]
        return "m/s^2" if ch in AXES else "rad/s^2"
    if name == "saturation_fraction":
        return "-"
    return ""


def fmt_value(v: Any) -> str:
    """Table cell: None/NaN -> "n/a", bools yes/no, floats 4 significant digits."""
    if v is None:
        return "n/a"
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return f"{float(v):.4g}" if math.isfinite(float(v)) else "n/a"
    return _cell(str(v))


def _cell(s: str) -> str:
    return s.replace("|", r"\|").replace("\n", " ")


METRIC_ORDER = (
    "final_position_error_m", "rms_position_error_m", "final_position_error_raw_m", "rms_position_error_raw_m",
    "max_position_error_after_settling_m", "settling_time_s", "reference_settling_time_s", "settling_lag_s",
    "settling_time_x_s", "settling_time_y_s", "settling_time_z_s",
    "overshoot_x_pct", "overshoot_y_pct", "overshoot_z_pct",
    "rms_error_x", "rms_error_y", "rms_error_z", "final_error_x", "final_error_y", "final_error_z",
    "peak_tilt_deg", "rms_motor_speed_error_rad_s", "rms_current_error_A",
    "saturation_fraction", "saturation_time_s", "energy_J",
)


def _metric_rows(metrics: Mapping[str, Any]) -> list[str]:
    names = [k for k in METRIC_ORDER if k in metrics]
    names += sorted(k for k in metrics if k not in METRIC_ORDER)
    lines = ["| metric | value | unit |", "|---|---:|---|"]
    lines += [f"| {_cell(k)} | {fmt_value(metrics[k])} | {_unit(k)} |" for k in names]
    return lines


def _fig_filename(f: Any, out: Path) -> tuple[str, str, str | None, str | None]:
    """(key, title, relative filename or None, note) of a FigureResult, a path or a mapping."""
    if isinstance(f, FigureResult):
        return f.key, f.title, f.filename, f.note
    if isinstance(f, Mapping):
        fn = f.get("filename") or f.get("path")
        rel = os.path.relpath(fn, out) if fn and os.path.isabs(str(fn)) else fn
        return str(f.get("key", rel)), str(f.get("title", rel)), rel, f.get("note")
    p = Path(f)
    rel = os.path.relpath(p, out) if p.is_absolute() else str(p)
    return p.stem, p.stem, rel, None


# Metric names as compute_metrics returns them (plus the runner's own), to pick them out of a flat summary.
METRIC_KEYS: frozenset[str] = frozenset(compute_metrics({})) | {"crashed", "completed", "real_time_factor"}
RUN_KEYS = ("scenario", "controller", "seed", "status", "crashed", "crash_reason", "error", "pass")


def split_summary(summary: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any], list[Mapping[str, Any]]]:
    """(run info, metrics, expectation rows) of a summary, nested or flat.

    Metrics are ``summary["metrics"]`` when given, else the known metric keys
    found at the top level (the runner's flat summary.json); expectation rows
    are ``summary["expectations"]`` or ``summary["expect"]``.
    """
    nested = summary.get("metrics")
    if isinstance(nested, Mapping):
        metrics = dict(nested)
    else:
        metrics = {k: v for k, v in summary.items()
                   if k in METRIC_KEYS or k.startswith("estimator_rms_error_")}
    exps = summary.get("expectations")
    if exps is None:
        exps = summary.get("expect")
    rows = [e for e in (exps or []) if isinstance(e, Mapping)]
    run = {k: v for k, v in summary.items()
           if k not in ("metrics", "expectations", "expect") and not (k in metrics and not isinstance(nested, Mapping))
           and (v is None or isinstance(v, str | int | float | bool))}
    for k in ("crashed", "completed"):  # run facts even when they travel with the metrics
        if k in metrics and k not in run:
            run[k] = metrics[k]
    return run, metrics, rows


def write_report(out_dir: str | os.PathLike[str], summary: Mapping[str, Any], figures: Sequence[Any], *,
                 log: Mapping[str, np.ndarray] | None = None, run_files: bool = True, draw: bool = True,
                 run_logs: Mapping[str, Any] | None = None) -> Path:
    """Write ``out_dir/report.md``: run info, metrics, expectations (pass/fail), figures; returns its path.

    ``summary``: scenario, controller, seed, status, crashed, crash_reason, ...
    with the metrics either nested under ``metrics`` or flat (the runner's
    summary.json), expectation rows (``evaluate_expectations``) under
    ``expectations`` or ``expect``; other scalar entries go to the run table.
    ``figures`` are ``FigureResult``s (from ``write_plots``), paths, or
    mappings with filename/title/note.

    With ``run_files`` the run directory's own files add what
    ``write_run_extras`` draws (PX4 runs: Fig. 15; MAVLink runs: the state
    source, the estimate-vs-truth figure and the estimate RMS rows, PX4's
    px4.ulg); ``log`` saves re-reading log.f64 for Fig. 15, ``run_logs``
    (``offboard``, ``sim_truth``) re-reading those. ``draw=False``: no figure
    is drawn here and the Figures section says so (``quadlink run --no-figures``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run, metrics, exps = split_summary(summary)
    extras = (write_run_extras(out, summary, log, draw=draw, run_logs=run_logs) if run_files
              else RunExtras((), {}, ()))
    if extras.figures:  # a figure drawn here replaces one of the same key the caller passed
        keys = {f.key for f in extras.figures}
        figures = [f for f in figures if _fig_filename(f, out)[0] not in keys] + list(extras.figures)
    lines = [f"# quadlink run: {fmt_value(summary.get('scenario'))}", ""]
    lines += ["| run | |", "|---|---|"]
    for k in RUN_KEYS[:5]:  # always shown, n/a when the summary does not say
        lines.append(f"| {k} | {fmt_value(run.get(k))} |")
    for k, v in run.items():
        if k not in RUN_KEYS[:5]:
            lines.append(f"| {_cell(str(k))} | {fmt_value(v)} |")
    lines.append("")

    metrics = {k: v for k, v in metrics.items() if k not in ("crashed", "completed")}
    lines += ["## Metrics", ""]
    if metrics or extras.metrics:
        lines += _metric_rows(metrics)
        lines += [f"| {_cell(k)} | {fmt_value(v)} | {_unit(k)} |" for k, v in extras.metrics.items()]
        lines += ["", "n/a: the metric could not be computed from this log (column absent, "
                  "window empty, or the error never stayed in the settling band)."]
        if extras.metrics:
            lines += ["", "estimate_rms_error_*: the companion's measured position minus the truth, computed "
                      "by this report from offboard.f64 and sim_truth.f64 (not in summary.json; "
                      "see State estimate)."]
    else:
        lines.append("No metrics in the summary.")
    lines.append("")

    lines += ["## Expectations", ""]
    if exps:
        n_pass = sum(1 for e in exps if e.get("pass"))
        lines.append(f"**{n_pass}/{len(exps)} passed**" + ("" if n_pass == len(exps) else " - FAILED"))
        lines += ["", "| metric | op | limit | value | result | note |", "|---|---|---:|---:|---|---|"]
        for e in exps:
            lines.append(f"| {_cell(str(e.get('metric')))} | {_cell(str(e.get('op')))} | {fmt_value(e.get('limit'))} "
                         f"| {fmt_value(e.get('value'))} | {'pass' if e.get('pass') else '**FAIL**'} "
                         f"| {_cell(str(e.get('note') or ''))} |")
    else:
        lines.append("The scenario states no expectations.")
    lines.append("")

    if extras.lines:
        lines += ["## State estimate", ""] + list(extras.lines)

    lines += ["## Figures", ""]
    stride = summary.get("report_row_stride")
    if stride:
        lines += [f"A long flight: the figures are drawn from one log row in {stride} (the metrics above "
                  "from every row).", ""]
    if not draw and not figures:
        lines += ["Not drawn (`quadlink run --no-figures`). The log (`log.f64`) has every series; "
                  "`quadlink export RUN_DIR --csv` writes it as CSV.", ""]
    skipped: list[str] = []
    for f in figures:
        key, title, rel, note = _fig_filename(f, out)
        if rel is None:
            skipped.append(f"- {_cell(title)} (`{key}`): not drawn: {note or 'no data'}")
            continue
        lines += [f"### {title}", "", f"![{title}]({Path(rel).as_posix()})", ""]
        if note:
            lines += [f"*Note: {note}*", ""]
    if skipped:
        lines += ["### Figures not drawn", ""] + skipped + [""]
    lines += faults_section(summary)
    path = out / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def faults_section(summary: Mapping[str, Any]) -> list[str]:
    """``## Faults`` of a run with ``summary["faults"]`` (bridge.faults): per link what was configured and
    what the proxy did, per direction; then the failsafes and how the flight ended. Empty without faults."""
    faults = summary.get("faults")
    if not isinstance(faults, Mapping) or not faults:
        return []
    out = ["## Faults", ""]
    counts = ("received", "sent", "dropped", "outage_dropped", "outage_held", "corrupted", "duplicated",
              "reordered", "delayed", "delay_mean_ms")
    for link, f in faults.items():
        cfg = f.get("config") or {}
        shown = ", ".join(f"{k} {fmt_value(v)}" for k, v in cfg.items()
                          if v not in (None, 0, 0.0) and not (k == "burst_length" and v == 1.0))
        out += [f"### {_cell(str(link))}", "", f"Configured: {shown or 'nothing'} (seed {fmt_value(f.get('seed'))})."]
        if not f.get("applied"):
            out += ["", f"Not applied: {_cell(str(f.get('note') or ''))}", ""]
            continue
        dirs = f.get("directions") or {}
        out += ["", "| direction | " + " | ".join(counts) + " |", "|---|" + "---:|" * len(counts)]
        for d, st in dirs.items():
            out.append(f"| {_cell(str(d))} | " + " | ".join(fmt_value(st.get(k)) for k in counts) + " |")
        o = f.get("outage")
        if o:
            out += ["", f"Outage configured {fmt_value(o.get('configured_s'))} s of vehicle time; seen from "
                    f"{fmt_value(o.get('started_vehicle_s'))} s to {fmt_value(o.get('ended_vehicle_s'))} s."]
        out.append("")
    flight = summary.get("flight") if isinstance(summary.get("flight"), Mapping) else {}
    out += [f"Flight ended: **{fmt_value(summary.get('flight_end'))}**; autopilot failsafes: "
            f"{fmt_value(flight.get('failsafes'))}; companion: {fmt_value(flight.get('companion_result'))}.", ""]
    events = [e for e in (flight.get("vehicle_events") or []) if isinstance(e, Mapping)]
    if events:
        out += ["| vehicle time [s] | event | mode / text |", "|---:|---|---|"]
        for e in events:
            what = e.get("text") if e.get("event") == "statustext" else (
                f"{e.get('mode')}{' armed' if e.get('armed') else ''}{' failsafe' if e.get('failsafe') else ''}")
            out.append(f"| {fmt_value(e.get('vehicle_time_s'))} | {_cell(str(e.get('event')))} | {_cell(str(what))} |")
        out.append("")
    return out


# ----------------------------------------------------------------------------- comparison

COMPARE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("rms_error_x", "RMS e_x [m]"), ("rms_error_y", "RMS e_y [m]"), ("rms_error_z", "RMS e_z [m]"),
    ("final_error_x", "final e_x [m]"), ("final_error_y", "final e_y [m]"), ("final_error_z", "final e_z [m]"),
    ("settling_time_s", "settling [s]"),
    ("overshoot_x_pct", "overshoot x [%]"), ("overshoot_y_pct", "overshoot y [%]"),
    ("overshoot_z_pct", "overshoot z [%]"),
    ("peak_tilt_deg", "peak tilt [deg]"), ("saturation_time_s", "motor sat. [s]"), ("energy_J", "energy [J]"),
)


def _run_metrics(log: Mapping[str, np.ndarray], summary: Mapping[str, Any]) -> Mapping[str, Any]:
    """The summary's metrics (nested or flat); computed from the log when it has none."""
    m = split_summary(summary)[1] if isinstance(summary, Mapping) else {}
    if not any(k in m for k, _ in COMPARE_COLUMNS):
        m = {**compute_metrics(log), **m}
    return m


def _overlay_position(runs: Sequence[tuple[str, Mapping[str, np.ndarray], Any]], out: Path) -> str | None:
    usable = [(lab, log) for lab, log, _ in runs if _has(log, "t_s", "x_m", "y_m", "z_m")]
    if not usable:
        return None
    fig, ax = _new_figure(2, 3, "Position and tracking error, all runs")
    for j, a in enumerate(AXES):
        ref_drawn = False
        for k, (lab, log) in enumerate(usable):
            t, p = _arr(log, "t_s"), _arr(log, f"{a}_m")
            _plot(ax[0, j], t, p, {"color": f"C{k}", "linewidth": 1.0}, lab)
            if _has(log, f"{a}_ref_m"):
                r = _arr(log, f"{a}_ref_m")
                if not ref_drawn:
                    _plot(ax[0, j], t, r, {"color": "gray", "linestyle": "-.", "linewidth": 1.0}, "reference")
                    ref_drawn = True
                e = _arr(log, f"e{a}_m") if _has(log, f"e{a}_m") else p - r
                _plot(ax[1, j], t, e, {"color": f"C{k}", "linewidth": 1.0}, lab)
        _finish(ax[0, j], f"{a} [m]", legend=True)
        _finish(ax[1, j], f"e{a} [m]", legend=True)
    return _save(fig, out, "compare_position")


def _overlay_tilt(runs: Sequence[tuple[str, Mapping[str, np.ndarray], Any]], out: Path) -> str | None:
    usable = [(lab, log) for lab, log, _ in runs if _has(log, "t_s", "phi_rad", "theta_rad")]
    if not usable:
        return None
    fig, ax = _new_figure(1, 1, "Tilt (angle of body z from world z), all runs", width=8.0)
    for k, (lab, log) in enumerate(usable):
        c = np.cos(_arr(log, "phi_rad")) * np.cos(_arr(log, "theta_rad"))
        _plot(ax[0, 0], _arr(log, "t_s"), np.degrees(np.arccos(np.clip(c, -1, 1))),
              {"color": f"C{k}", "linewidth": 1.0}, lab)
    _finish(ax[0, 0], "tilt [deg]", legend=True)
    return _save(fig, out, "compare_tilt")


def _overlay_motors(runs: Sequence[tuple[str, Mapping[str, np.ndarray], Any]], out: Path) -> str | None:
    usable = [(lab, log) for lab, log, _ in runs if _has(log, "t_s") and _motors(log, "omega_{}_rad_s")]
    if not usable:
        return None
    n = max(len(_motors(log, "omega_{}_rad_s")) for _, log in usable)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig, ax = _new_figure(rows, cols, "Rotor speeds, all runs")
    for i in range(1, n + 1):
        a = ax[(i - 1) // cols, (i - 1) % cols]
        for k, (lab, log) in enumerate(usable):
            if _has(log, f"omega_{i}_rad_s"):
                _plot(a, _arr(log, "t_s"), _arr(log, f"omega_{i}_rad_s"), {"color": f"C{k}", "linewidth": 0.8}, lab)
        _finish(a, f"ω{str(i).translate(SUB)} [rad/s]", legend=True)
    return _save(fig, out, "compare_motor_speed")


def write_comparison(out_dir: str | os.PathLike[str],
                     runs: Sequence[tuple[str, Mapping[str, np.ndarray], Mapping[str, Any]]]) -> Path:
    """Write ``out_dir/compare.md``: one table (a row per run) and overlay plots; returns its path.

    Metrics come from each summary's ``metrics`` when present, else are computed
    from the log; ``crashed`` from the summary (n/a when it does not say).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    header = ["controller"] + [h for _, h in COMPARE_COLUMNS] + ["crashed"]
    lines = ["# quadlink comparison", ""]
    scen = {str(s.get("scenario")) for _, _, s in runs if isinstance(s, Mapping) and s.get("scenario") is not None}
    if scen:
        lines += [f"Scenario: {', '.join(_cell(s) for s in sorted(scen))}", ""]
    lines += ["| " + " | ".join(header) + " |", "|---|" + "---:|" * len(COMPARE_COLUMNS) + "---|"]
    for label, log, summary in runs:
        m = _run_metrics(log, summary)
        cells = [_cell(str(label))] + [fmt_value(m.get(k)) for k, _ in COMPARE_COLUMNS]
        summ = summary if isinstance(summary, Mapping) else {}
        crashed = summ.get("crashed", m.get("crashed"))
        cell = fmt_value(crashed)
        if crashed and summ.get("crash_reason"):
            cell = f"yes ({_cell(str(summ['crash_reason']))})"
        status = summ.get("status")
        if status not in (None, "completed", "crashed"):  # a failed or interrupted run is not comparable
            cell += f" (run {_cell(str(status))})"
        cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "n/a: not computable from that run's log (e.g. never settled, no step on that axis).", ""]
    for title, fn in (("Position and tracking error", _overlay_position), ("Tilt", _overlay_tilt),
                      ("Rotor speeds", _overlay_motors)):
        rel = fn(runs, out)
        if rel is None:
            lines += [f"*{title}: not drawn (columns absent in every run).*", ""]
        else:
            lines += [f"## {title}", "", f"![{title}]({rel})", ""]
    path = out / "compare.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- replication figures
# Used by bridge.replicate (``quadlink replicate``): figures beyond one run's Figures 4-14, drawn from
# series the replication extracts from several runs (each a few (n,) arrays, not whole logs).

def draw_fig15(log: Mapping[str, np.ndarray], out_dir: str | os.PathLike[str], *, through: str,
               key: str = "fig15_position_5_3") -> FigureResult:
    """Paper Fig. 15 (Section 5.3) from any run's log: (a-c) position and reference, (d-f) e = p - p_ref.

    ``through`` names the autopilot in the loop ("PX4 v1.13.3 SITL (lockstep, rates)", "the mock
    autopilot"); the title says it, so a mock run is never shown as PX4's.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return _position_figure(log, out, key, f"Fig. 15: position and tracking error through {through}",
                            "position/reference columns absent in the log", panel_titles=True)


def draw_raw_target_error(log: Mapping[str, np.ndarray], raw_target_m: np.ndarray,
                          out_dir: str | os.PathLike[str], key: str = "fig06b_raw_target") -> FigureResult:
    """Fig. 6 against both references: position with the shaped reference and the raw target (a-c),
    and the error to each (d-f). ``raw_target_m``: (n, 3), ``bridge.metrics.raw_target_series``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = "Fig. 6 (b): errors against the shaped reference and against the raw step target"
    raw = np.asarray(raw_target_m, dtype=float)
    need = [f"{a}_m" for a in AXES] + [f"{a}_ref_m" for a in AXES]
    if not _has(log, "t_s", *need) or raw.shape != (_arr(log, "t_s").size, 3):
        return FigureResult(key, title, None, "position/reference columns or the raw target absent")
    t = _arr(log, "t_s")
    fig, ax = _new_figure(2, 3, title)
    for j, a in enumerate(AXES):
        p, r = _arr(log, f"{a}_m"), _arr(log, f"{a}_ref_m")
        _plot(ax[0, j], t, p, MEAS, f"{a}₁")
        _plot(ax[0, j], t, r, REF, "shaped reference")
        _plot(ax[0, j], t, raw[:, j], {"color": "tab:blue", "linestyle": ":", "linewidth": 1.2}, "raw target")
        _finish(ax[0, j], f"{a} [m]", legend=True)
        ax[0, j].set_title(f"({'abc'[j]}) {a}")
        _plot(ax[1, j], t, p - r, MEAS, "to the shaped reference")
        _plot(ax[1, j], t, p - raw[:, j], {"color": "tab:blue", "linewidth": 1.0}, "to the raw target")
        ax[1, j].set_yscale("symlog", linthresh=1e-4)
        _finish(ax[1, j], f"e{a} [m] (symlog)", legend=True)
        ax[1, j].set_title(f"({'def'[j]}) error in {a}")
    return FigureResult(key, title, _save(fig, out, key))


def draw_error_norms(series: Sequence[tuple[str, np.ndarray, np.ndarray]], out_dir: str | os.PathLike[str],
                     key: str, title: str, ylabel: str = "|p - p_ref| [m]") -> FigureResult:
    """Several runs' error norms over time on a log scale: ``series`` = (label, t [s], |e| [m])."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    usable = [(lab, np.asarray(t, float), np.asarray(e, float)) for lab, t, e in series
              if np.asarray(t).size and np.isfinite(np.asarray(e, float)).any()]
    if not usable:
        return FigureResult(key, title, None, "no run with a position error")
    fig, ax = _new_figure(1, 1, title, width=9.0)
    for k, (lab, t, e) in enumerate(usable):
        _plot(ax[0, 0], t, np.maximum(e, 1e-7), {"color": f"C{k}", "linewidth": 0.9}, lab)
    ax[0, 0].set_yscale("log")
    _finish(ax[0, 0], ylabel, legend=True)
    return FigureResult(key, title, _save(fig, out, key))


def draw_estimate_panels(panels: Sequence[tuple[str, np.ndarray, np.ndarray, str, np.ndarray, str, str]],
                         out_dir: str | os.PathLike[str], key: str, title: str, cols: int = 2) -> FigureResult:
    """A grid of estimator-vs-truth panels in the paper's style (estimate black, truth red dash-dot).

    Each panel: (title, t [s], estimate, estimate label, truth, truth label, y label).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not panels:
        return FigureResult(key, title, None, "no panels")
    rows = math.ceil(len(panels) / cols)
    fig, ax = _new_figure(rows, cols, title)
    for k, (ptitle, t, est, est_lab, truth, truth_lab, ylab) in enumerate(panels):
        a = ax[k // cols, k % cols]
        _plot(a, np.asarray(t, float), np.asarray(truth, float), REF, truth_lab)
        _plot(a, np.asarray(t, float), np.asarray(est, float), MEAS, est_lab)
        _finish(a, ylab, legend=True)
        a.set_title(ptitle, fontsize="medium")
    for k in range(len(panels), rows * cols):
        ax[k // cols, k % cols].set_visible(False)
    return FigureResult(key, title, _save(fig, out, key))
