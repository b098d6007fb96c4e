"""The run log is a binary float64 log: exact, byte-deterministic, readable at any cut; CSV is an export."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bridge.logging import (STANDARD_COLUMNS, LogWriter, columns_path, export_csv, log_row_count, read_columns,
                            read_last_row, read_log, standard_columns)

AWKWARD = np.array([1.0 / 3.0, 0.1 + 0.2, -0.0, 5e-324, 1.7976931348623157e308, -1e-300,
                    np.nan, np.inf, -np.inf, 123456789.123456789, 0.0, 1.0])


def _rows(n: int, ncol: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    data = rng.standard_normal((n, ncol)) * 10.0 ** rng.integers(-12, 12, size=(n, ncol))
    data[: AWKWARD.size, 0] = AWKWARD
    return data


def test_round_trip_is_bit_exact_across_partial_buffers(tmp_path):
    cols = ["t_s", "x_m", "y_m"]
    data = _rows(1300, 3)  # 1300 = 2 full 512-row blocks + a partial one flushed by close()
    with LogWriter(tmp_path / "a.f64", cols, buffer_rows=512) as w:
        for row in data:
            w.write_row(row)
        assert w.n_rows == 1300
    log = read_log(tmp_path / "a.f64")
    assert list(log) == cols
    got = np.column_stack([log[c] for c in cols])
    # Same bits: NaN where NaN, signed zero kept, subnormals and the largest double exact.
    assert got.shape == data.shape
    assert np.array_equal(got, data, equal_nan=True)
    assert np.array_equal(np.signbit(got), np.signbit(data))


def test_the_column_file_comes_first_and_the_data_file_is_whole_rows_of_little_endian_float64(tmp_path):
    p = tmp_path / "log.f64"
    w = LogWriter(p, ["a", "b"], buffer_rows=7)
    # before any row: the column file says everything a reader needs, the data file is empty
    assert columns_path(p) == tmp_path / "log.columns.json" and read_columns(p) == ("a", "b")
    assert p.read_bytes() == b"" and read_log(p)["a"].size == 0
    for i in range(50):
        w.write_row(np.array([i, 2.0 * i]))
    w.close()
    raw = p.read_bytes()
    assert len(raw) == 50 * 2 * 8  # no header, no padding: rows of 2 float64
    got = np.frombuffer(raw, dtype="<f8").reshape(-1, 2)  # any tool reads it without quadlink
    assert got[4].tolist() == [4.0, 8.0] and got[-1].tolist() == [49.0, 98.0]


def test_identical_runs_give_byte_identical_files_whatever_the_buffer_size(tmp_path):
    data = _rows(700, 5, seed=3)
    cols = [f"c{i}" for i in range(5)]
    paths = []
    for k, buf in enumerate((512, 512, 1, 1000)):
        p = tmp_path / f"run{k}.f64"
        w = LogWriter(p, cols, buffer_rows=buf)
        for row in data:
            w.write_row(row)
        w.close()
        paths.append(p)
    ref = paths[0].read_bytes()
    for p in paths[1:]:
        assert p.read_bytes() == ref


def test_log_is_complete_and_readable_after_the_run_raised(tmp_path):
    p = tmp_path / "crash.f64"
    w = LogWriter(p, ["t_s", "z_m"], buffer_rows=512)
    with pytest.raises(RuntimeError):
        try:
            for i in range(600):  # one full block written, 88 rows still buffered at the crash
                w.write_row(np.array([i * 1e-3, -0.5 * i]))
                if i == 599:
                    raise RuntimeError("vehicle crashed")
        finally:
            w.close()
    log = read_log(p)
    assert log["t_s"].size == 600
    assert log["z_m"][-1] == -0.5 * 599


def test_a_file_cut_at_any_byte_reads_as_its_whole_rows(tmp_path):
    """A writer killed mid-block (kill -9, power cut) leaves a prefix of the file: every whole row is read."""
    cols = ["t_s", "x_m", "y_m"]
    data = _rows(40, 3, seed=5)
    full = tmp_path / "full.f64"
    with LogWriter(full, cols, buffer_rows=16) as w:
        for row in data:
            w.write_row(row)
    raw = full.read_bytes()
    row_bytes = 3 * 8
    for cut in (0, 1, 7, 8, row_bytes - 1, row_bytes, row_bytes + 5, 17 * row_bytes + 11, len(raw) - 1, len(raw)):
        p = tmp_path / f"cut{cut}.f64"
        p.write_bytes(raw[:cut])
        columns_path(p).write_bytes(columns_path(full).read_bytes())
        log = read_log(p)
        n = cut // row_bytes
        assert log_row_count(p) == n and list(log) == cols
        got = np.column_stack([log[c] for c in cols])
        assert np.array_equal(got, data[:n], equal_nan=True), cut
        last = read_last_row(p)
        assert (last is None) if n == 0 else (np.array([last[c] for c in cols]).tobytes() == data[n - 1].tobytes())


def test_rows_are_visible_block_by_block_while_the_log_is_written(tmp_path):
    p = tmp_path / "live.f64"
    w = LogWriter(p, ["t_s", "z_m"], buffer_rows=4)
    for i in range(10):
        w.write_row([i * 1e-3, float(i)])
    assert log_row_count(p) == 8  # two blocks of 4 in the file, 2 rows buffered
    assert read_last_row(p) == {"t_s": 7e-3, "z_m": 7.0}
    w.close()
    assert log_row_count(p) == 10 and read_last_row(p)["z_m"] == 9.0


def test_context_manager_closes_on_exception(tmp_path):
    p = tmp_path / "ctx.f64"
    with pytest.raises(ZeroDivisionError):
        with LogWriter(p, ["a"]) as w:
            w.write_row([1.5])
            1 / 0
    assert w.closed
    assert read_log(p)["a"].tolist() == [1.5]


def test_flush_makes_rows_visible_before_close(tmp_path):
    p = tmp_path / "f.f64"
    w = LogWriter(p, ["a", "b"])
    w.write_row([1.0, 2.0])
    assert read_log(p)["a"].size == 0  # still in the buffer: no row yet, readable
    w.flush()
    assert read_log(p)["b"].tolist() == [2.0]
    w.close()
    w.close()  # idempotent
    with pytest.raises(ValueError):
        w.write_row([3.0, 4.0])


def test_a_log_without_rows_reads_as_empty_columns(tmp_path):
    p = tmp_path / "empty.f64"
    LogWriter(p, ["t_s", "x_m"]).close()
    log = read_log(p)
    assert set(log) == {"t_s", "x_m"}
    assert all(a.size == 0 and a.dtype == np.float64 for a in log.values())


def test_bad_rows_and_bad_columns_are_rejected(tmp_path):
    w = LogWriter(tmp_path / "b.f64", ["a", "b", "c"])
    with pytest.raises(ValueError):
        w.write_row(np.zeros(4))
    w.close()
    with pytest.raises(ValueError, match="duplicate"):
        LogWriter(tmp_path / "d.f64", ["a", "a"])
    with pytest.raises(ValueError):
        LogWriter(tmp_path / "e.f64", ["a,b"])  # the CSV export's header must stay one field a name
    with pytest.raises(ValueError):
        LogWriter(tmp_path / "g.f64", [])
    with pytest.raises(ValueError, match="binary"):
        LogWriter(tmp_path / "log.csv", ["a"])  # a binary file named .csv would mislead every tool
    (tmp_path / "x.columns.json").write_text('{"format": "quadlink-log", "version": 99, "dtype": "<f8", "columns": ["a"]}')
    (tmp_path / "x.f64").write_bytes(b"")
    with pytest.raises(ValueError, match="version"):
        read_log(tmp_path / "x.f64")


def test_write_row_is_a_cheap_copy(tmp_path):
    cols = [f"c{i}" for i in range(100)]
    w = LogWriter(tmp_path / "fast.f64", cols, buffer_rows=20_000)
    row = np.arange(100, dtype=float)
    n = 10_000
    t0 = time.perf_counter()
    for _ in range(n):
        w.write_row(row)
    per_call_us = (time.perf_counter() - t0) / n * 1e6
    w.close()
    assert per_call_us < 20.0, per_call_us  # measured ~1 us: a slice copy, no formatting
    assert read_log(tmp_path / "fast.f64")["c99"].size == n


def test_csv_export_has_the_old_header_and_loads_back_to_the_same_bits(tmp_path):
    cols = ["t_s", "x_m", "y_m", "landed"]
    data = _rows(1000, 4, seed=11)
    p = tmp_path / "log.f64"
    with LogWriter(p, cols, buffer_rows=300) as w:
        for row in data:
            w.write_row(row)
    csv = tmp_path / "log.csv"
    assert export_csv(p, csv, block_rows=64) == 1000  # blocks smaller than the log: streamed
    text = csv.read_text()
    lines = text.split("\n")
    assert lines[0] == "t_s,x_m,y_m,landed" and lines[-1] == "" and len(lines) == 1002 and "\r" not in text
    back = np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)
    binary = read_log(p)
    for j, c in enumerate(cols):
        assert back[:, j].tobytes() == binary[c].tobytes(), c  # %.17g round-trips every float64 bit
    assert lines[1].split(",")[0] == "%.17g" % data[0, 0]


def test_standard_columns_follow_the_contract():
    cols = STANDARD_COLUMNS
    assert cols[0] == "t_s" and cols[-1] == "landed"
    assert len(set(cols)) == len(cols)
    for name in ("ex_m", "vz_ref_m_s", "psi_ref_rad", "omega_ref_4_rad_s", "current_ref_1_A", "voltage_3_V",
                 "U4_N_m", "battery_current_A", "wind_Tz_N_m", "sat_motor_4", "sat_voltage_1"):
        assert name in cols
    assert sum(c.startswith("omega_ref_") for c in cols) == 4
    assert sum(c.startswith("omega_") and not c.startswith("omega_ref_") for c in standard_columns(6)) == 6
