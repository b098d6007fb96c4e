"""The figures' speed-ups change no pixel: ticks built only inside the view, drawing children that
collect no garbage, figures laid out ahead of time, the log mapped instead of read, and workers forked
before the run give the PNGs of the stock settings byte for byte. Two style rules save drawing: a
column's time axis is numbered once, at its bottom, and labels are plain Unicode text, not mathtext."""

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


def test_figures_laid_out_ahead_draw_the_same_png_bytes_as_fresh_ones(tmp_path):
    log = synthetic_log(n=600)
    keys = KEYS + ("fig04_wind", "fig11_current")
    fresh = rp.write_plots(log, tmp_path / "fresh", TEL, only=keys, workers=1)
    steps = rp._prebuild_steps()
    for _ in range(52):  # 2 x 4, 2 x 4 and 2 x 3 complete, then a 2 x 3 with two of its six panels ticked
        next(steps)
    steps.close()
    assert rp._PREBUILT and any(rp._PREBUILT.values())
    try:
        ahead = rp.write_plots(log, tmp_path / "ahead", TEL, only=keys, workers=1)
        used = {k: len(v) for k, v in rp._PREBUILT.items()}
    finally:
        rp._PREBUILT.clear()
    assert used[(2, 4, (16.8, 6.3))] == 0 and used[(2, 3, (4.2 * 3, 6.3))] == 0  # taken, not built again
    assert ahead == fresh and all(f.filename for f in fresh)
    for f in fresh:
        assert (tmp_path / "ahead" / f.filename).read_bytes() == (tmp_path / "fresh" / f.filename).read_bytes(), f.key


def test_a_layout_abandoned_midway_is_never_handed_out():
    steps = rp._prebuild_steps(((2, 4),))
    for _ in range(3):  # three of its eight panels
        next(steps)
    steps.close()
    assert not any(rp._PREBUILT.values())
    rp._PREBUILT.clear()


def test_the_paper_figures_parse_no_mathtext(tmp_path, monkeypatch):
    """Each "$...$" label costs ~3 ms of pyparsing: the labels are Unicode (φ, ξ, ω, subscript digits)."""
    from matplotlib.mathtext import MathTextParser

    parsed: list[str] = []
    real = MathTextParser.parse
    monkeypatch.setattr(MathTextParser, "parse", lambda self, s, *a, **k: parsed.append(s) or real(self, s, *a, **k))
    figs = rp.write_plots(synthetic_log(n=300), tmp_path, TEL, workers=1)
    assert len(figs) == len(rp.FIGURE_KEYS) and all(f.filename for f in figs)
    assert parsed == []


def test_a_mapped_log_reads_as_read_log(tmp_path):
    from bridge.logging import LOG_FILE, LogWriter, read_log

    log = synthetic_log(n=50)
    path = tmp_path / LOG_FILE
    with LogWriter(path, list(log)) as w:
        w.write_rows(np.column_stack(list(log.values())))
    with open(path, "ab") as f:
        f.write(b"\0" * 12)  # a trailing partial row, from a writer that died mid-row: dropped by both
    mapped, read = rp._MappedLog(path), read_log(path)
    assert list(mapped) == list(read) and len(mapped) == len(read)
    assert "x_m" in mapped and "nope" not in mapped and mapped.get("nope") is None
    for name in read:
        np.testing.assert_array_equal(mapped[name], read[name])
        assert mapped[name].flags.c_contiguous and mapped[name] is mapped[name]  # copied out once


def test_a_column_sharing_its_time_range_numbers_only_its_bottom_axis():
    fig, ax = rp._new_figure(2, 2, "t")
    for a in ax[:, 0]:
        a.plot([0.0, 20.0], [0.0, 1.0])
    ax[0, 1].plot([0.0, 20.0], [0.0, 1.0])
    ax[1, 1].plot([0.0, 5.0], [0.0, 1.0])  # another x range: the panel above keeps its numbers
    rp._bottom_time_labels_only(fig)
    shown = [[a.xaxis.get_tick_params()["labelbottom"] if "labelbottom" in a.xaxis.get_tick_params() else True
              for a in row] for row in ax]
    assert shown == [[False, True], [True, True]]


EARLY = """
import os, sys, time
from pathlib import Path
import numpy as np
sys.path.insert(0, "tests")
import bridge.report as rp
from bridge.logging import LOG_FILE, LogWriter
from test_report import MOTOR_TEL, OUTER_TEL, synthetic_log
out = Path(sys.argv[1])
log = synthetic_log(n=600)
with LogWriter(out / LOG_FILE, list(log)) as w:
    w.write_rows(np.column_stack(list(log.values())))
KEYS = ("fig06_position", "fig08_attitude", "fig10_motor_speed", "fig13_motor_speed_estimators")  # FIGURES order
TEL = OUTER_TEL + MOTOR_TEL
parent = os.getpid()
"""


def _early(tmp_path: Path, body: str) -> subprocess.CompletedProcess[str]:
    """Run ``body`` after EARLY in a fresh process (no other thread there, so the workers may fork)."""
    (tmp_path / "run").mkdir()
    return subprocess.run([sys.executable, "-c", EARLY + body, str(tmp_path / "run")],
                          cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=90)


def test_workers_forked_before_the_run_draw_the_same_figures_and_bytes_as_write_plots(tmp_path):
    r = _early(tmp_path, """
early = rp.EarlyFigureWorkers.start(workers=2)
assert early is not None and early.n == 2
got = early.draw(out / LOG_FILE, out / "early", TEL, only=KEYS)
ref = rp.write_plots(log, out / "here", TEL, only=KEYS, workers=1)
assert got == ref and [f.key for f in got] == list(KEYS) and all(f.filename for f in got), got
for f in got:
    assert (out / "early" / f.filename).read_bytes() == (out / "here" / f.filename).read_bytes(), f.key
assert early.pid == 0  # reaped
print("ok")
""")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_a_figure_that_fails_in_a_worker_is_named_in_its_result_and_the_others_are_drawn(tmp_path):
    r = _early(tmp_path, """
def boom(log, out, tel):
    raise RuntimeError("no ink")
rp.FIGURES = tuple((k, boom if k == "fig08_attitude" else fn) for k, fn in rp.FIGURES)
early = rp.EarlyFigureWorkers.start(workers=2)
got = {f.key: f for f in early.draw(out / LOG_FILE, out, TEL, only=KEYS)}
assert got["fig08_attitude"].filename is None and "no ink" in got["fig08_attitude"].note
assert all(got[k].filename for k in KEYS if k != "fig08_attitude")
print("ok")
""")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_the_figures_of_a_worker_that_died_are_drawn_by_the_parent(tmp_path):
    r = _early(tmp_path, """
fn13 = dict(rp.FIGURES)["fig13_motor_speed_estimators"]
def dies_in_a_worker(log, out, tel):
    if os.getpid() != parent:
        os._exit(3)  # as if killed
    return fn13(log, out, tel)
rp.FIGURES = tuple((k, dies_in_a_worker if k == "fig13_motor_speed_estimators" else fn) for k, fn in rp.FIGURES)
early = rp.EarlyFigureWorkers.start(workers=2)
got = early.draw(out / LOG_FILE, out, TEL, only=KEYS)
assert [f.key for f in got] == list(KEYS) and all(f.filename for f in got), got
print("ok")
""")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def _gone(pid: int, within_s: float = 10.0) -> bool:
    """The process has ended (absent, or a zombie nobody has reaped yet)."""
    import time

    end = time.monotonic() + within_s
    while time.monotonic() < end:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
                    return True
        except (FileNotFoundError, ProcessLookupError):
            return True
        time.sleep(0.05)
    return False


def test_workers_never_outlive_a_run_that_closes_them_or_dies(tmp_path):
    r = _early(tmp_path, """
early = rp.EarlyFigureWorkers.start(workers=2)
time.sleep(0.2)
pid = early.pid
early.close()  # the run failed before its figures: nothing drawn, nothing left
assert early.pid == 0 and not any((out).glob("*.png"))
try:
    os.kill(pid, 0)
    raise SystemExit("worker still there")
except ProcessLookupError:
    pass
late = rp.EarlyFigureWorkers.start(workers=2)
print(late.pid, flush=True)
os._exit(0)  # the parent dies without a word
""")
    assert r.returncode == 0, r.stderr
    assert _gone(int(r.stdout.strip()))
