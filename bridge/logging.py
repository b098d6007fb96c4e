"""Binary run logs: one float64 row per step, appended in blocks (docs/architecture.md, "Log").

A log is two files:

- ``NAME.columns.json``, written once, first (atomically: a temporary file
  renamed into place): ``{"format": "quadlink-log", "version": 1, "dtype":
  "<f8", "columns": [...]}``;
- ``NAME.f64``, the rows: raw little-endian float64, ``len(columns)`` values a
  row, rows one after another, no header and nothing ever rewritten.

How it works: ``LogWriter`` copies every row into a preallocated float64 block
(``write_row`` is one numpy slice assignment: no formatting, no allocation).
When the block is full, on ``flush()`` and on ``close()`` the block's bytes
are appended to the data file in one unbuffered ``write``. ``close()`` is
idempotent and safe in a ``finally`` after the run raised.

Why binary and why this layout: no formatting cost in the loop (``%.17g``
was a fifth of a 1 kHz step) and none reading it back (``np.loadtxt`` took
seconds and ~0.5 GB for a 20 s run); exact by construction (the bits
themselves: NaN, -0.0, subnormals); deterministic (two identical runs give
byte-identical files whatever the block size); and readable after a crash by
construction: the data file is append-only, so a file cut at any byte is
whole rows plus at most one partial row, which ``read_log`` drops (rows =
size // row bytes). Nothing to repair, no header to patch at close (an
``.npy`` would need its shape rewritten, and a reader that ignores it after a
crash). Any tool reads it: ``np.fromfile(path).reshape(-1, len(columns))``,
``np.memmap``, MATLAB ``fread``, ... CSV is an export (``export_csv``,
``quadlink export RUN_DIR --csv``), with the same header and ``%.17g`` rows
as the CSV logs this replaced.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import numpy as np

FLOAT_FORMAT = "%.17g"  # CSV export: 17 significant digits, every float64 round-trips exactly
DTYPE = np.dtype("<f8")  # little-endian float64 on every machine
FORMAT_NAME = "quadlink-log"
FORMAT_VERSION = 1
LOG_SUFFIX = ".f64"
COLUMNS_SUFFIX = ".columns.json"

# The logs of a run directory (bridge.runner, bridge.mock_run): name -> file.
LOG_FILE = "log.f64"  # the run's log, one row per controller step (architecture.md "Log")
TRUTH_FILE = "sim_truth.f64"  # MAVLink runs: the simulator's truth after every HIL step (bridge.truthlog)
OFFBOARD_FILE = "offboard.f64"  # MAVLink runs: the companion's control steps (bridge.mavlink.offboard)
RUN_LOGS = (LOG_FILE, TRUTH_FILE, OFFBOARD_FILE)


def standard_columns(n_motors: int = 4) -> tuple[str, ...]:
    """The fixed log columns of architecture.md ("Log"), before the controller's telemetry.

    Motor indices are 1-based in names (the paper's motors 1..n).
    """
    motors = range(1, n_motors + 1)
    cols: list[str] = [
        "t_s",
        "x_m", "y_m", "z_m", "x_ref_m", "y_ref_m", "z_ref_m", "ex_m", "ey_m", "ez_m",
        "vx_m_s", "vy_m_s", "vz_m_s", "vx_ref_m_s", "vy_ref_m_s", "vz_ref_m_s",
        "phi_rad", "theta_rad", "psi_rad", "phi_d_rad", "theta_d_rad", "psi_ref_rad",
        "p_rad_s", "q_rad_s", "r_rad_s",
    ]
    cols += [f"omega_{i}_rad_s" for i in motors]
    cols += [f"omega_ref_{i}_rad_s" for i in motors]
    cols += [f"current_{i}_A" for i in motors]
    cols += [f"current_ref_{i}_A" for i in motors]
    cols += [f"voltage_{i}_V" for i in motors]
    cols += ["U1_N", "U2_N", "U3_N", "U4_N_m", "v_bat_V", "battery_current_A",
             "wind_vx_m_s", "wind_vy_m_s", "wind_vz_m_s",
             "wind_Fx_N", "wind_Fy_N", "wind_Fz_N", "wind_Tx_N_m", "wind_Ty_N_m", "wind_Tz_N_m"]
    cols += [f"sat_motor_{i}" for i in motors]
    cols += [f"sat_voltage_{i}" for i in motors]
    cols += ["landed"]
    return tuple(cols)


STANDARD_COLUMNS: tuple[str, ...] = standard_columns(4)


def columns_path(path: str | os.PathLike[str]) -> Path:
    """The column file of a log: ``log.f64`` -> ``log.columns.json``."""
    p = Path(path)
    return p.with_name((p.stem if p.suffix == LOG_SUFFIX else p.name) + COLUMNS_SUFFIX)


def _check_columns(columns: Sequence[str]) -> tuple[str, ...]:
    cols = tuple(str(c) for c in columns)
    if not cols:
        raise ValueError("LogWriter: at least one column is needed")
    if len(set(cols)) != len(cols):
        dup = sorted({c for c in cols if cols.count(c) > 1})
        raise ValueError(f"LogWriter: duplicate column names {dup}")
    # names become the CSV export's header: keep them plain
    bad = [c for c in cols if not c or any(ch in c for ch in ',"\n\r ')]
    if bad:
        raise ValueError(f"LogWriter: column names must be non-empty without comma, quote, space or newline: {bad}")
    return cols


class LogWriter:
    """Append-only binary log with a fixed set of float64 columns.

    ``LogWriter(path, columns, buffer_rows=512)``; ``write_row(values)`` with
    ``values`` of shape ``(len(columns),)``; ``flush()``; ``close()``; also a
    context manager. ``path`` is the data file (``.f64``); the column file
    (``columns_path(path)``) is written first, then the data file is created
    (truncated), so a reader sees a valid, empty log from the start.
    """

    def __init__(self, path: str | os.PathLike[str], columns: Sequence[str], *, buffer_rows: int = 512) -> None:
        cols = _check_columns(columns)
        if buffer_rows < 1:
            raise ValueError("LogWriter: buffer_rows must be >= 1")
        self.path = os.fspath(path)
        if self.path.lower().endswith(".csv"):
            raise ValueError(f"LogWriter: {self.path}: the log is binary (name it .f64); "
                             "CSV is an export (bridge.logging.export_csv, quadlink export RUN_DIR --csv)")
        self.columns = cols
        self._buf = np.empty((int(buffer_rows), len(cols)), dtype=DTYPE)
        self._n = 0  # rows in the buffer
        self._rows_written = 0  # rows already in the file
        meta = columns_path(self.path)
        tmp = meta.with_name(meta.name + ".tmp")
        tmp.write_text(_columns_json(cols), encoding="utf-8")
        os.replace(tmp, meta)  # never a half-written column file
        # Unbuffered: one write() per block straight to the OS, nothing held back in a Python buffer.
        self._file = open(self.path, "wb", buffering=0)

    @property
    def n_rows(self) -> int:
        """Rows accepted so far (written or buffered)."""
        return self._rows_written + self._n

    @property
    def closed(self) -> bool:
        return self._file is None

    def write_row(self, values: np.ndarray | Sequence[float]) -> None:
        """Copy one row into the buffer (cheap); appends the block to the file when it is full."""
        if self._file is None:
            raise ValueError(f"LogWriter: write_row on a closed log ({self.path})")
        # Slice assignment checks the length (a wrong-length array raises ValueError).
        self._buf[self._n, :] = values
        self._n += 1
        if self._n == self._buf.shape[0]:
            self._write_block()

    @property
    def buffer(self) -> np.ndarray:
        """The row buffer (buffer_rows, len(columns)), for a writer that fills row ``n_buffered`` in place
        (a compiled step) and then calls ``commit_row``."""
        return self._buf

    @property
    def n_buffered(self) -> int:
        """Rows in the buffer, not yet in the file: the next ``write_row`` goes to ``buffer[n_buffered]``."""
        return self._n

    def commit_row(self) -> None:
        """``write_row(buffer[n_buffered])``: the row was filled in place."""
        if self._file is None:
            raise ValueError(f"LogWriter: commit_row on a closed log ({self.path})")
        self._n += 1
        if self._n == self._buf.shape[0]:
            self._write_block()

    def write_rows(self, block: np.ndarray) -> None:
        """Append a block of rows (shape (k, len(columns))) after the buffered ones, straight to the file."""
        if self._file is None:
            raise ValueError(f"LogWriter: write_rows on a closed log ({self.path})")
        block = np.ascontiguousarray(block, dtype=DTYPE)
        if block.ndim != 2 or block.shape[1] != len(self.columns):
            raise ValueError(f"LogWriter: expected rows of {len(self.columns)} columns, got shape {block.shape}")
        self._write_block()
        view = memoryview(block).cast("B")
        done = 0
        while done < len(view):
            done += self._file.write(view[done:])
        self._rows_written += block.shape[0]

    def _write_block(self) -> None:
        n, f = self._n, self._file
        if n == 0 or f is None:
            return
        view = memoryview(self._buf[:n]).cast("B")  # the block's bytes, no copy
        done = 0
        while done < len(view):  # a raw write may be partial
            done += f.write(view[done:])
        self._rows_written += n
        self._n = 0

    def flush(self) -> None:
        """Append the buffered rows to the file (visible to readers from now on)."""
        self._write_block()

    def close(self) -> None:
        """Flush and close; idempotent, safe in ``finally`` after an exception."""
        f = self._file
        if f is None:
            return
        try:
            self._write_block()
        finally:
            self._file = None
            f.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:  # last resort: never leave a block behind in memory
        try:
            self.close()
        except Exception:
            pass


def _columns_json(cols: tuple[str, ...]) -> str:
    return json.dumps({"format": FORMAT_NAME, "version": FORMAT_VERSION, "dtype": DTYPE.str,
                       "layout": "row-major rows of len(columns) values, no header; "
                                 "rows = file size // (8 * len(columns)), a trailing partial row is dropped",
                       "columns": list(cols)}, indent=1) + "\n"


def read_columns(path: str | os.PathLike[str]) -> tuple[str, ...]:
    """The column names of the log ``path`` (its ``.columns.json``); ValueError if it is not a quadlink log."""
    meta = columns_path(path)
    try:
        doc = json.loads(meta.read_text(encoding="utf-8"))
    except FileNotFoundError:
        if os.fspath(path).lower().endswith(".csv"):
            raise ValueError(f"read_log: {os.fspath(path)} is a CSV export; read it with "
                             "numpy.loadtxt(path, delimiter=',', skiprows=1)") from None
        raise
    except ValueError as exc:
        raise ValueError(f"read_log: {meta}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise ValueError(f"read_log: {meta}: not a quadlink log column file")
    if doc.get("version") != FORMAT_VERSION or doc.get("dtype") != DTYPE.str:
        raise ValueError(f"read_log: {meta}: version {doc.get('version')!r}, dtype {doc.get('dtype')!r}; "
                         f"this reader knows version {FORMAT_VERSION}, {DTYPE.str}")
    cols = doc.get("columns")
    if not isinstance(cols, list) or not cols or not all(isinstance(c, str) for c in cols):
        raise ValueError(f"read_log: {meta}: no column list")
    return tuple(cols)


def log_row_count(path: str | os.PathLike[str], n_columns: int | None = None) -> int:
    """Whole rows in the log's data file now (0 when absent): its size // the row's bytes. Costs a stat."""
    try:
        n = n_columns if n_columns is not None else len(read_columns(path))
        return os.stat(path).st_size // (DTYPE.itemsize * n)
    except (OSError, ValueError):
        return 0


def read_log(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read a log written by ``LogWriter``: column name -> float64 array (rows in file order).

    The whole rows (a trailing partial row, from a writer that died
    mid-block, is dropped) are read in large blocks straight into one
    column-major array, so each column is a contiguous array (all of them
    views of that one array) and the memory is the log's size plus one
    block. A log with no rows gives zero-length arrays.
    """
    cols = read_columns(path)
    nc = len(cols)
    with open(path, "rb") as f:
        n_rows = os.fstat(f.fileno()).st_size // (DTYPE.itemsize * nc)
        by_column = np.empty((nc, n_rows), dtype=np.float64)
        done = 0
        block = max(1, READ_BLOCK_BYTES // (DTYPE.itemsize * nc))
        while done < n_rows:
            k = min(block, n_rows - done)
            rows = np.fromfile(f, dtype=DTYPE, count=k * nc)
            k = rows.size // nc
            if k == 0:  # the file was cut between the stat and the read
                break
            by_column[:, done:done + k] = rows[:k * nc].reshape(k, nc).T
            done += k
    if done < n_rows:
        by_column = by_column[:, :done].copy()
    return {name: by_column[j] for j, name in enumerate(cols)}


READ_BLOCK_BYTES = 4 << 20  # read_log's block: large enough for few reads, small beside a long log
# Logs up to this size are read whole (fast); larger ones through LogColumns, a group of columns at a time.
WHOLE_READ_MAX_BYTES = 48 << 20


def read_log_columns(path: str | os.PathLike[str], names: Sequence[str], *, every: int = 1
                     ) -> dict[str, np.ndarray]:
    """Only the columns ``names`` of a log (every ``every``-th row from the first), in one pass over the file.

    Memory is those columns plus one block, however long the log: what a long flight's summary and
    figures need instead of ``read_log``'s whole table. Unknown names raise KeyError.
    """
    cols = read_columns(path)
    index = {c: j for j, c in enumerate(cols)}
    missing = [n for n in names if n not in index]
    if missing:
        raise KeyError(f"read_log_columns: {os.fspath(path)} has no column {missing[0]!r}")
    if every < 1:
        raise ValueError("read_log_columns: every must be >= 1")
    nc = len(cols)
    sel = np.array([index[n] for n in names], dtype=np.intp)
    with open(path, "rb") as f:
        n_rows = os.fstat(f.fileno()).st_size // (DTYPE.itemsize * nc)
        n_out = -(-n_rows // every) if n_rows else 0
        # One array per column (not views of one table), so that dropping a column frees its memory.
        out = [np.empty(n_out, dtype=np.float64) for _ in names]
        block = max(every, (READ_BLOCK_BYTES // (DTYPE.itemsize * nc)) // every * every)
        done = got = 0
        while done < n_rows:
            k = min(block, n_rows - done)
            rows = np.fromfile(f, dtype=DTYPE, count=k * nc)
            k = rows.size // nc
            if k == 0:
                break
            part = rows[:k * nc].reshape(k, nc)[::every]  # block starts are multiples of every
            m = part.shape[0]
            for j, c in enumerate(sel):
                out[j][got:got + m] = part[:, c]
            got += m
            done += k
    return {name: out[j][:got] for j, name in enumerate(names)}


class LogColumns(Mapping[str, np.ndarray]):
    """A log on disk as a column mapping that holds only the columns last asked for.

    ``prefetch(names)`` reads a group of columns in one pass (dropping the group held before);
    ``log[name]`` of a column not held reads that one column. bridge.metrics prefetches one group
    per section, so a long flight's summary needs a few columns' memory, not the whole log's.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.columns = read_columns(path)
        self._held: dict[str, np.ndarray] = {}

    def prefetch(self, names: Sequence[str]) -> None:
        want = [n for n in dict.fromkeys(names) if n in self.columns]
        self._held = read_log_columns(self.path, want) if want else {}

    def __getitem__(self, name: str) -> np.ndarray:
        got = self._held.get(name)
        if got is None:
            if name not in self.columns:
                raise KeyError(name)
            got = self._held[name] = read_log_columns(self.path, [name])[name]
        return got

    def __iter__(self):
        return iter(self.columns)

    def __len__(self) -> int:
        return len(self.columns)

    def __contains__(self, name: object) -> bool:
        return name in self.columns


def log_size_bytes(path: str | os.PathLike[str]) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


def read_last_row(path: str | os.PathLike[str]) -> dict[str, float] | None:
    """The newest whole row of a log being written (one seek and one read, however long the log), or None."""
    try:
        cols = read_columns(path)
        row_bytes = DTYPE.itemsize * len(cols)
        with open(path, "rb") as f:
            n = os.fstat(f.fileno()).st_size // row_bytes
            if n == 0:
                return None
            f.seek((n - 1) * row_bytes)
            raw = f.read(row_bytes)
    except (OSError, ValueError):
        return None
    if len(raw) != row_bytes:
        return None
    return dict(zip(cols, np.frombuffer(raw, dtype=DTYPE).tolist()))


def export_csv(path: str | os.PathLike[str], csv_path: str | os.PathLike[str], *, block_rows: int = 4096) -> int:
    """Write the log ``path`` as CSV to ``csv_path``; returns the rows written.

    The header is the column names joined by commas, every value ``%.17g``
    (exact round trip; ``nan``/``inf`` as such), "\\n" line ends: the CSV logs
    of before the binary log, byte for byte. Streams in blocks: memory stays
    small however long the log.
    """
    cols = read_columns(path)
    nc = len(cols)
    row_fmt = ",".join([FLOAT_FORMAT] * nc) + "\n"
    rows = 0
    with open(path, "rb") as src, open(csv_path, "w", encoding="utf-8", newline="") as dst:
        total = os.fstat(src.fileno()).st_size // (DTYPE.itemsize * nc)
        dst.write(",".join(cols) + "\n")
        while rows < total:
            k = min(block_rows, total - rows)
            block = np.fromfile(src, dtype=DTYPE, count=k * nc)
            k = block.size // nc
            if k == 0:
                break
            dst.write((row_fmt * k) % tuple(block[:k * nc].tolist()))
            rows += k
    return rows
