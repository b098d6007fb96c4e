"""The figures' speed-ups change no pixel: ticks built only inside the view, and drawing children that
collect no garbage, give the PNGs of the stock matplotlib settings byte for byte."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

import bridge.report as rp
from test_report import MOTOR_TEL, OUTER_TEL, synthetic_log

TEL = OUTER_TEL + MOTOR_TEL
KEYS = ("fig06_position", "fig08_attitude", "fig13_motor_speed_estimators")


def test_the_locator_returns_only_the_ticks_inside_the_view_where_the_stock_one_returns_more():
    from matplotlib.ticker import AutoLocator

    fig, axes = rp._new_figure(1, 1, "t")
    ax = axes[0, 0]
    ax.plot([0.0, 20.0], [-1130.0, 37.0])
    lo, hi = sorted(ax.get_ylim())
    ours = np.asarray(ax.yaxis.get_major_locator()())
    stock = AutoLocator()
    stock.set_axis(ax.yaxis)
    theirs = np.asarray(stock())
    assert ours.size and np.all((ours >= lo) & (ours <= hi))
    assert theirs.size > ours.size  # the stock one builds ticks the axis would never draw
    np.testing.assert_array_equal(ours, theirs[(theirs >= lo) & (theirs <= hi)])


def test_in_view_ticks_draw_the_same_png_bytes_as_the_stock_locator(tmp_path, monkeypatch):
    log = synthetic_log(n=600)
    log["xi1_x"] = -900.0 * (1.0 - np.exp(-log["t_s"]))  # a range whose stock ticks overshoot the view
    ours = rp.write_plots(log, tmp_path / "ours", TEL, only=KEYS, workers=1)
    from matplotlib.ticker import AutoLocator

    monkeypatch.setattr(rp, "_in_view_locator", AutoLocator)
    stock = rp.write_plots(log, tmp_path / "stock", TEL, only=KEYS, workers=1)
    assert ours == stock and all(f.filename for f in ours)
    for f in ours:
        assert (tmp_path / "ours" / f.filename).read_bytes() == (tmp_path / "stock" / f.filename).read_bytes(), f.key


def test_drawing_children_collect_no_garbage_and_the_parent_still_does():
    """In a fresh process (no other thread, so fork is safe)."""
    code = """
import gc
from pathlib import Path
import bridge.report as rp
def probe(log, out, tel):
    return rp.FigureResult("probe", str(gc.isenabled()), None)
got = rp._draw_forked([("a", probe), ("b", probe)], {}, Path("."), (), 2)
print([f.title for f in got], gc.isenabled())
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "['False', 'False'] True", r.stdout
