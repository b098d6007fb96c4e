"""A long flight's log is read a few columns at a time: the same numbers, not the whole table in memory."""

from pathlib import Path

import numpy as np
import pytest

from bridge import runner
from bridge.logging import LogColumns, LogWriter, read_log, read_log_columns
from bridge.metrics import compute_metrics
from bridge.runner import run_inprocess
from bridge.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A 3 s paper run (every column a real run writes)."""
    sc = load_scenario(ROOT / "scenarios" / "paper_simulink.yaml", ["duration_s=3"])
    return run_inprocess(sc, tmp_path_factory.mktemp("run") / "r", progress=False, write_report=False)


def test_selected_columns_are_the_logs_columns(flown):
    path = flown.out_dir / "log.f64"
    whole = read_log(path)
    names = ["t_s", "omega_3_rad_s", "xi2_z", "x_m"]
    got = read_log_columns(path, names)
    for n in names:
        assert np.array_equal(got[n], whole[n], equal_nan=True)
    every = read_log_columns(path, names, every=7)
    for n in names:
        assert np.array_equal(every[n], whole[n][::7], equal_nan=True)


def test_a_stride_across_read_blocks_keeps_every_kth_row(tmp_path, monkeypatch):
    import bridge.logging as lg

    monkeypatch.setattr(lg, "READ_BLOCK_BYTES", 8 * 3 * 10)  # 10 rows a block, stride 4: blocks cut strides
    path = tmp_path / "l.f64"
    with LogWriter(path, ["a", "b", "c"]) as w:
        for i in range(103):
            w.write_row([i, -i, 0.5 * i])
    got = read_log_columns(path, ["c", "a"], every=4)
    assert np.array_equal(got["a"], np.arange(0, 103, 4, dtype=float))
    assert np.array_equal(got["c"], 0.5 * np.arange(0, 103, 4))


def test_unknown_column_is_a_clear_error(flown):
    with pytest.raises(KeyError, match="no column 'nope'"):
        read_log_columns(flown.out_dir / "log.f64", ["t_s", "nope"])


def test_metrics_from_column_groups_equal_metrics_from_the_whole_log(flown):
    path = flown.out_dir / "log.f64"
    a = compute_metrics(read_log(path))
    b = compute_metrics(LogColumns(path))
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), k


def test_a_long_run_summarises_and_reports_from_column_groups(tmp_path, monkeypatch):
    """Past WHOLE_READ_MAX_BYTES the run reads LogColumns and draws from every k-th row (it says so)."""
    monkeypatch.setattr(runner, "WHOLE_READ_MAX_BYTES", 1)
    monkeypatch.setattr(runner, "REPORT_MAX_ROWS", 500)
    sc = load_scenario(ROOT / "scenarios" / "paper_simulink.yaml", ["duration_s=2"])
    res = run_inprocess(sc, tmp_path / "r", progress=False, figures=False)
    assert isinstance(res.log, LogColumns)
    whole = compute_metrics(read_log(tmp_path / "r" / "log.f64"))
    assert res.summary["rms_position_error_m"] == whole["rms_position_error_m"]
    assert res.summary["peak_tilt_deg"] == whole["peak_tilt_deg"]
    report = (tmp_path / "r" / "report.md").read_text()
    assert "one log row in 5" in report  # 2001 rows, at most 500 drawn
