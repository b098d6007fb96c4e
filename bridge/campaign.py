"""``quadlink campaign``: Monte-Carlo campaigns of one scenario on a Dask cluster.

    quadlink campaign SCENARIO --samples N --vary KEY=uniform(A,B) [--vary KEY=normal(M,S)|choice(a,b,...)]
                     [--controllers robust,nominal,px4_pid] [--seed S] [--mode inprocess|mock]
                     [--scheduler tcp://HOST:8786] [--workers K] [--set KEY=VALUE ...] [--keep] --out DIR

or the same as a ``campaign:`` block in the scenario file (command-line
options win; ``--vary`` adds to or replaces the block's keys)::

    campaign:
      samples: 200
      seed: 1
      controllers: [robust, nominal]
      mode: inprocess
      set: [duration_s=10]
      vary:
        wind.speed_kmh: uniform(0, 40)
        variations.m: normal(1.0, 0.05)
        wind.model: choice(paper_gust, constant)

How it works. Sample ``i`` draws its values from its own generator,
``numpy.random.default_rng(SeedSequence([seed, i]))``: first the run's seed
(the scenario's single ``seed``: wind and sensor noise), then each varied key
in order. A sample's values therefore depend only on (seed, i): the same seed
gives the same campaign, and a larger ``--samples`` extends it without
changing the samples already drawn. Each sample is flown by every controller
(the identical plant, wind and seed: a fair comparison), so a campaign has
``samples x controllers`` runs. A run is the scenario loaded with ``--set``
overrides (``bridge.scenario.load_scenario``), exactly what ``quadlink run
SCENARIO --controller C --seed S --set KEY=VALUE ...`` does, and that command
is stored with each row to replay it.

Runs are Dask tasks (``run_sample``): on a local ``dask.distributed``
cluster (one single-threaded worker process per core) or on an existing one
(``--scheduler``; its workers need quadlink installed and must see the
scenario file and DIR at the same paths). A run flies in process
(``bridge.runner.run_inprocess``, no figures) or through the MAVLink chain
(``--mode mock``) in ``DIR/samples/<i>-<controller>/``, deleted after unless
``--keep``. Whatever goes wrong in a run (an invalid drawn value, an
exception, a worker process that dies) becomes a row with status ``failed``
and the error text; it never stops the campaign.

Results stream to ``DIR/results.parquet``, a Parquet dataset (a directory of
part files, read whole by ``pyarrow.parquet.read_table`` or
``pandas.read_parquet``): every second or so the rows finished since the last
write go into a new part, written to a hidden temporary name and renamed, so
the dataset is readable at any moment, also after a crash. A rerun with the
same DIR reads it and skips the runs it holds (``--retry-failed`` flies the
failed ones again; the newest attempt wins). At the end the parts are
compacted into one, then ``DIR/summary.json`` (counts, wall time, throughput,
per-controller statistics) and ``DIR/report.md`` (success rates, error
histograms, a success heat map over two varied parameters, the worst runs
with their replay commands) are written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import shutil
import socket
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

CONTROLLERS = ("robust", "nominal", "px4_pid")
MODES = ("inprocess", "mock")
EXIT_BAD_INPUT = 2
RESULTS = "results.parquet"
# Metrics copied from each run's summary into its row (bridge.metrics; None when not computable).
METRICS = ("final_position_error_m", "rms_position_error_m", "max_position_error_after_settling_m",
           "settling_time_s", "peak_tilt_deg", "rms_motor_speed_error_rad_s", "rms_current_error_A",
           "saturation_fraction", "energy_J")
# Keys the campaign itself sets per run: varying them would contradict the run's controller or seed.
RESERVED_KEYS = ("seed", "controller.name", "esc.mode")
FLUSH_INTERVAL_S = 1.0  # at most this much finished work is only in memory


class CampaignError(ValueError):
    """Bad campaign input (the user's): the message says what was found and what was expected."""


# ----------------------------------------------------------------------------- distributions
_DIST = re.compile(r"^\s*(uniform|normal|loguniform|randint|choice)\s*\((.*)\)\s*$", re.DOTALL)


@dataclass(frozen=True)
class Distribution:
    """One varied value: ``uniform(A,B)``, ``normal(M,S)``, ``loguniform(A,B)``, ``randint(A,B)`` (inclusive)
    or ``choice(a,b,...)`` (YAML values, equally likely)."""

    kind: str
    args: tuple[Any, ...]
    text: str

    @classmethod
    def parse(cls, text: str, key: str = "") -> "Distribution":
        where = f"--vary {key}={text}" if key else text
        m = _DIST.match(str(text))
        if not m:
            raise CampaignError(f"{where}: expected uniform(A,B), normal(M,S), loguniform(A,B), randint(A,B) "
                                "or choice(a,b,...)")
        kind, inner = m.group(1), m.group(2)
        items = [s.strip() for s in inner.split(",")]
        if kind == "choice":
            if not inner.strip() or any(not s for s in items):
                raise CampaignError(f"{where}: choice needs one or more comma-separated values")
            try:
                vals = tuple(yaml.safe_load(s) for s in items)
            except yaml.YAMLError as e:
                raise CampaignError(f"{where}: a choice is not a YAML value: {e}") from None
            return cls(kind, vals, f"choice({', '.join(items)})")
        if len(items) != 2:
            raise CampaignError(f"{where}: {kind} takes two numbers")
        try:
            a, b = (int(s) for s in items) if kind == "randint" else (float(s) for s in items)
        except ValueError:
            raise CampaignError(f"{where}: {kind} takes two {'integers' if kind == 'randint' else 'numbers'}") from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise CampaignError(f"{where}: the bounds must be finite")
        if kind in ("uniform", "loguniform", "randint") and not a <= b:
            raise CampaignError(f"{where}: expected A <= B")
        if kind == "loguniform" and a <= 0:
            raise CampaignError(f"{where}: loguniform needs 0 < A <= B")
        if kind == "normal" and b < 0:
            raise CampaignError(f"{where}: the standard deviation must be >= 0")
        return cls(kind, (a, b), f"{kind}({items[0]}, {items[1]})")

    def draw(self, rng: np.random.Generator) -> Any:
        a = self.args
        if self.kind == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if self.kind == "normal":
            return float(rng.normal(a[0], a[1]))
        if self.kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(a[0]), math.log(a[1]))))
        if self.kind == "randint":
            return int(rng.integers(a[0], a[1], endpoint=True))
        return a[int(rng.integers(len(a)))]

    @property
    def numeric(self) -> bool:
        if self.kind != "choice":
            return True
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.args)

    @property
    def arrow_type(self) -> str:
        """The Parquet column type of the drawn values: int64, float64, bool or string."""
        if self.kind == "randint":
            return "int64"
        if self.kind != "choice":
            return "float64"
        vals = self.args
        if all(isinstance(v, bool) for v in vals):
            return "bool"
        if all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            return "int64"
        if self.numeric:
            return "float64"
        return "string"


def yaml_text(value: Any) -> str:
    """``value`` as the text of a ``--set KEY=TEXT`` that YAML reads back as exactly ``value``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        r = repr(value)
        if r in ("inf", "-inf", "nan"):
            return {"inf": ".inf", "-inf": "-.inf", "nan": ".nan"}[r]
        if "e" in r and "." not in r.split("e")[0]:
            mant, exp = r.split("e")
            r = f"{mant}.0e{exp}"  # YAML 1.1 reads 1e-05 as a string; 1.0e-05 is a float
        return r
    text = yaml.safe_dump(value, default_flow_style=True, width=10**9).strip()
    if text.endswith("..."):
        text = text[:-3].strip()
    return text


# ----------------------------------------------------------------------------- the campaign
@dataclass(frozen=True)
class CampaignSpec:
    """What a campaign flies. ``scenario`` is the file the runs load (absolute)."""

    scenario: str
    samples: int
    vary: tuple[tuple[str, Distribution], ...]
    controllers: tuple[str, ...] = ("robust",)
    seed: int = 0
    mode: str = "inprocess"
    overrides: tuple[str, ...] = ()  # --set for every run, before the varied values
    scenario_shown: str = ""  # the path as given (the replay commands use it)

    def identity(self) -> dict[str, Any]:
        """What must match for a rerun into the same DIR to resume it (``samples`` may grow)."""
        return {"scenario": self.scenario, "vary": [[k, d.text] for k, d in self.vary],
                "controllers": list(self.controllers), "seed": self.seed, "mode": self.mode,
                "set": list(self.overrides)}


@dataclass(frozen=True)
class Sample:
    index: int
    seed: int
    values: tuple[tuple[str, Any], ...]

    def overrides(self) -> list[str]:
        return [f"{k}={yaml_text(v)}" for k, v in self.values]


def draw_sample(spec: CampaignSpec, index: int) -> Sample:
    """Sample ``index`` of the campaign: its run seed and varied values (depend on (seed, index) only)."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, index]))
    run_seed = int(rng.integers(0, 2**31 - 1))
    return Sample(index, run_seed, tuple((k, d.draw(rng)) for k, d in spec.vary))


def draw_samples(spec: CampaignSpec) -> list[Sample]:
    return [draw_sample(spec, i) for i in range(spec.samples)]


def run_overrides(spec: CampaignSpec, sample: Sample, controller: str) -> list[str]:
    """The --set list of one run, in the order ``quadlink run`` applies its options."""
    mode = "open_loop" if controller == "px4_pid" else "speed_loop"
    return ([f"controller.name={controller}", f"esc.mode={mode}", *spec.overrides, *sample.overrides(),
             f"seed={sample.seed}"])


def replay_command(spec: CampaignSpec, sample: Sample, controller: str) -> str:
    """The ``quadlink run`` command that flies this run again."""
    args = ["quadlink", "run", spec.scenario_shown or spec.scenario, "--controller", controller,
            "--seed", str(sample.seed)]
    if spec.mode != "inprocess":
        args += ["--mode", spec.mode]
    for o in (*spec.overrides, *sample.overrides()):
        args += ["--set", o]
    return shlex.join(args)


# ----------------------------------------------------------------------------- one run (a Dask task)
def run_sample(task: Mapping[str, Any]) -> dict[str, Any]:
    """Fly one run and return its result row; never raises (a failure is a row with status ``failed``).

    ``task``: scenario (path), overrides (list of ``key=value``), mode, run_dir, keep, plus the row's
    identity (sample, controller, seed) which is copied into the row.
    """
    t0 = time.perf_counter()
    row: dict[str, Any] = {"sample": task["sample"], "controller": task["controller"], "seed": task["seed"],
                           "status": "failed", "success": False, "error": None, "crash_reason": None,
                           "sim_s": None, "wall_s": None, "real_time_factor": None,
                           "worker": f"{socket.gethostname()}:{os.getpid()}"}
    for m in METRICS:
        row[m] = None
    run_dir = Path(task["run_dir"])
    try:
        from .scenario import load_scenario

        scenario = load_scenario(task["scenario"], list(task["overrides"]))
        shutil.rmtree(run_dir, ignore_errors=True)  # a previous attempt's leftovers
        run_dir.mkdir(parents=True, exist_ok=True)
        if task["mode"] == "mock":
            from .mock_run import run_mock

            res = run_mock(scenario, run_dir, progress=False, write_report=False)
        else:
            from .runner import run_inprocess

            res = run_inprocess(scenario, run_dir, progress=False, write_report=False)
        s = res.summary
        status = s.get("status")
        row["status"] = status if status in ("completed", "crashed") else "failed"
        row["success"] = bool(s.get("pass"))
        row["error"] = s.get("error") or (None if row["status"] != "failed" else f"run status {status!r}")
        row["crash_reason"] = s.get("crash_reason")
        row["sim_s"] = _float(s.get("duration_s"))
        row["wall_s"] = _float(s.get("wall_s"))
        row["real_time_factor"] = _float(s.get("real_time_factor"))
        for m in METRICS:
            row[m] = _float(s.get(m))
    except Exception as exc:  # noqa: BLE001 - every failure is a result
        from .scenario import ScenarioError

        row["status"], row["success"] = "failed", False
        where = ""
        if not isinstance(exc, ScenarioError):  # a bad drawn value says it all; a bug also says where
            last = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
            where = f" (at {Path(last[0].filename).name}:{last[0].lineno})" if last else ""
        row["error"] = f"{type(exc).__name__}: {exc}{where}"
    finally:
        if not task.get("keep"):
            shutil.rmtree(run_dir, ignore_errors=True)
    row["task_wall_s"] = time.perf_counter() - t0
    return row


def _float(v: Any) -> float | None:
    if isinstance(v, bool) or v is None:
        return None if v is None else float(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


# ----------------------------------------------------------------------------- results (Parquet dataset)
def result_schema(spec: CampaignSpec):
    """The Arrow schema of results.parquet: identity, varied values, status, metrics, replay command."""
    import pyarrow as pa

    types = {"int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_(), "string": pa.string()}
    fields = [pa.field("sample", pa.int64()), pa.field("controller", pa.string()), pa.field("seed", pa.int64())]
    fields += [pa.field(k, types[d.arrow_type]) for k, d in spec.vary]
    fields += [pa.field("status", pa.string()), pa.field("success", pa.bool_()), pa.field("error", pa.string()),
               pa.field("crash_reason", pa.string())]
    fields += [pa.field(m, pa.float64()) for m in METRICS]
    fields += [pa.field("sim_s", pa.float64()), pa.field("wall_s", pa.float64()),
               pa.field("real_time_factor", pa.float64()), pa.field("task_wall_s", pa.float64()),
               pa.field("worker", pa.string()), pa.field("attempt", pa.int64()),
               pa.field("finished_unix_s", pa.float64()), pa.field("replay", pa.string())]
    return pa.schema(fields)


class ResultStore:
    """``DIR/results.parquet``: a directory of Parquet parts, each complete before it gets its name."""

    def __init__(self, path: Path, schema: Any) -> None:
        self.path, self.schema = path, schema
        path.mkdir(parents=True, exist_ok=True)
        self._n = max((int(m.group(1)) for p in path.glob("part-*.parquet")
                       if (m := re.match(r"part-(\d+)", p.name))), default=-1) + 1

    def parts(self) -> list[Path]:
        return sorted(self.path.glob("part-*.parquet"))

    def read_rows(self) -> list[dict[str, Any]]:
        """Every stored row, the newest attempt of each (sample, controller) only."""
        import pyarrow.parquet as pq

        rows: dict[tuple[int, str], dict[str, Any]] = {}
        for p in self.parts():
            try:
                table = pq.read_table(p)
            except Exception:  # noqa: BLE001 - a part that cannot be read is skipped (its runs fly again)
                continue
            for r in table.to_pylist():
                key = (int(r["sample"]), str(r["controller"]))
                old = rows.get(key)
                if old is None or (r.get("attempt") or 0) >= (old.get("attempt") or 0):
                    rows[key] = r
        return sorted(rows.values(), key=lambda r: (r["sample"], r["controller"]))

    def append(self, rows: Sequence[Mapping[str, Any]]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not rows:
            return
        table = pa.Table.from_pylist([{f.name: r.get(f.name) for f in self.schema} for r in rows], schema=self.schema)
        final = self.path / f"part-{self._n:06d}.parquet"
        tmp = self.path / f".part-{self._n:06d}.{os.getpid()}.tmp"  # hidden: never read as part of the dataset
        pq.write_table(table, tmp)
        os.replace(tmp, final)
        self._n += 1

    def compact(self) -> None:
        """Rewrite the dataset as one part (newest attempts only); safe to interrupt at any point."""
        old = self.parts()
        if len(old) <= 1:
            return
        rows = self.read_rows()
        self.append(rows)  # the new part first: a crash here leaves duplicates, which read_rows drops
        for p in old:
            p.unlink(missing_ok=True)


# ----------------------------------------------------------------------------- spec from file and command line
def _scenario_block(path: Path) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """(the file's YAML mapping without its ``campaign:`` block, the block) or (None, None) if unreadable."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None, None  # load_scenario reports it properly
    if not isinstance(data, dict) or "campaign" not in data:
        return data if isinstance(data, dict) else None, None
    block = data.pop("campaign")
    if not isinstance(block, dict):
        raise CampaignError(f"{path}: campaign: expected a mapping (samples, vary, controllers, seed, mode, set), "
                            f"found {block!r}")
    return data, block


def _stripped_copy(path: Path, data: dict[str, Any], out: Path) -> Path:
    """The scenario without its campaign block, in DIR, its ``extends`` made absolute (the loader's input)."""
    ext = data.get("extends")
    if isinstance(ext, str):
        data["extends"] = str((path.parent / ext).resolve())
    elif isinstance(ext, list):
        data["extends"] = [str((path.parent / e).resolve()) if isinstance(e, str) else e for e in ext]
    out.mkdir(parents=True, exist_ok=True)
    dest = out / "scenario.yaml"
    header = f"# {path} without its campaign: block (written by quadlink campaign; the runs load this file)\n"
    dest.write_text(header + yaml.safe_dump(data, sort_keys=False, allow_unicode=True), encoding="utf-8")
    return dest


def _walk(tree: Any, key: str) -> bool:
    node = tree
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def build_spec(scenario: str, out: Path, *, samples: int | None = None, vary: Sequence[str] = (),
               controllers: str | Sequence[str] | None = None, seed: int | None = None, mode: str | None = None,
               overrides: Sequence[str] = ()) -> CampaignSpec:
    """The campaign from the scenario file's ``campaign:`` block and the command line (which wins).

    Raises CampaignError or bridge.scenario.ScenarioError (bad input), OSError (unreadable file).
    """
    from .scenario import load_scenario, scenario_to_dict

    path = Path(scenario)
    data, raw_block = _scenario_block(path) if path.is_file() else (None, None)
    block = dict(raw_block or {})
    unknown = set(block) - {"samples", "vary", "controllers", "seed", "mode", "set"}
    if unknown:
        raise CampaignError(f"{scenario}: campaign: unknown key(s) {', '.join(sorted(unknown))} "
                            "(expected samples, vary, controllers, seed, mode, set)")
    load_path, shown = path, scenario
    if data is not None and raw_block is not None:
        load_path = _stripped_copy(path, data, out)
        shown = str(load_path)
    # vary: the block's, then the command line's (same key: the command line wins)
    pairs: dict[str, Distribution] = {}
    bv = block.get("vary") or {}
    if not isinstance(bv, dict):
        raise CampaignError(f"{scenario}: campaign.vary: expected a mapping KEY: uniform(A,B) | ..., found {bv!r}")
    for k, v in bv.items():
        pairs[str(k)] = Distribution.parse(str(v), str(k))
    for item in vary:
        k, sep, v = item.partition("=")
        if not sep or not k.strip():
            raise CampaignError(f"--vary {item}: expected KEY=uniform(A,B) | normal(M,S) | choice(a,b,...)")
        pairs[k.strip()] = Distribution.parse(v, k.strip())
    for k in pairs:
        if k in RESERVED_KEYS:
            raise CampaignError(f"--vary {k}: set by the campaign itself (use --seed / --controllers)")
    n = samples if samples is not None else block.get("samples")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise CampaignError(f"--samples: expected an integer >= 1, found {n!r}")
    ctl = controllers if controllers is not None else block.get("controllers", ("robust",))
    if isinstance(ctl, str):
        ctl = [c.strip() for c in ctl.split(",") if c.strip()]
    ctl = tuple(ctl)
    if not ctl or any(c not in CONTROLLERS for c in ctl) or len(set(ctl)) != len(ctl):
        raise CampaignError(f"--controllers {','.join(map(str, ctl))}: expected a comma-separated list of "
                            f"distinct {', '.join(CONTROLLERS)}")
    sd = seed if seed is not None else block.get("seed", 0)
    if not isinstance(sd, int) or isinstance(sd, bool) or sd < 0:
        raise CampaignError(f"--seed: expected an integer >= 0, found {sd!r}")
    md = mode if mode is not None else block.get("mode", "inprocess")
    if md not in MODES:
        raise CampaignError(f"--mode: expected one of {', '.join(MODES)}, found {md!r}")
    bset = block.get("set") or []
    if not isinstance(bset, list) or not all(isinstance(s, str) for s in bset):
        raise CampaignError(f"{scenario}: campaign.set: expected a list of 'key.path=value' strings")
    ovr = tuple(bset) + tuple(overrides)
    # The base scenario must load for every controller, and each varied key must name a scenario value:
    # bad input is reported before any cluster starts (a bad *drawn value* is a failed run instead).
    for c in ctl:
        mode_c = "open_loop" if c == "px4_pid" else "speed_loop"
        base = load_scenario(load_path, [f"controller.name={c}", f"esc.mode={mode_c}", *ovr])
    tree = scenario_to_dict(base)
    for k in pairs:
        if not _walk(tree, k):
            raise CampaignError(f"--vary {k}: not a key path of the scenario (e.g. wind.speed_kmh, variations.m)")
    return CampaignSpec(scenario=str(load_path.resolve()), samples=n, vary=tuple(pairs.items()), controllers=ctl,
                        seed=sd, mode=md, overrides=ovr, scenario_shown=shown)


# ----------------------------------------------------------------------------- progress
class CampaignProgress:
    """A one-line progress bar on stderr (like bridge.runner.Progress); silent when stderr is not a TTY."""

    def __init__(self, total: int, label: str, enabled: bool | None = None) -> None:
        self.total, self.label = total, label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._t0 = time.perf_counter()
        self._last = 0.0

    def update(self, done: int, failed: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.2 and done < self.total:
            return
        self._last = now
        frac = done / self.total if self.total else 1.0
        wall = now - self._t0
        rate = done / wall if wall > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        eta_txt = f"{eta / 60:5.1f} min" if math.isfinite(eta) else "   ?"
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {done}/{self.total} runs, {failed} failed, "
                         f"{rate:5.2f} runs/s, ETA {eta_txt}  ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


# ----------------------------------------------------------------------------- the driver
@dataclass
class CampaignResult:
    out_dir: Path
    summary: dict[str, Any]
    exit_code: int
    rows: list[dict[str, Any]] = field(default_factory=list)


# Scheduler settings of a campaign's local cluster. A worker holds only the run it is flying
# (worker-saturation 1.0, not Dask's 1.1, which queues a second task there), so a run that kills its
# process takes no other run with it; such a run is retried once on another worker (a process can die
# of something else), then reported as failed (KilledWorker). An existing scheduler (--scheduler) keeps
# its own settings.
DASK_CONFIG = {"distributed.scheduler.allowed-failures": 1, "distributed.scheduler.worker-saturation": 1.0}


def local_cluster(workers: int | None = None):
    """A local process cluster on 127.0.0.1: ``workers`` single-threaded worker processes (default: every core)."""
    import logging

    import dask
    from distributed import LocalCluster

    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    with dask.config.set(DASK_CONFIG):
        # the scheduler's HTTP endpoints on a free port: 8787 may belong to someone else's cluster
        return LocalCluster(n_workers=workers or cores, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)


def _cluster(scheduler: str | None, workers: int | None):
    """(client, cluster or None): a client of a new local cluster, or of an existing scheduler."""
    from distributed import Client

    if scheduler:
        return Client(scheduler, timeout="30s"), None
    cluster = local_cluster(workers)
    return Client(cluster), cluster


def run_campaign(spec: CampaignSpec, out_dir: str | os.PathLike[str], *, scheduler: str | None = None,
                 workers: int | None = None, keep: bool = False, retry_failed: bool = False,
                 progress: bool | None = None, task_fn: Callable[[Mapping[str, Any]], dict[str, Any]] = run_sample,
                 report: bool = True) -> CampaignResult:
    """Run (or resume) a campaign into ``out_dir``; returns its summary. ``task_fn`` is the per-run task."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ident_path = out / "campaign.json"
    ident = spec.identity()
    if ident_path.is_file():
        try:
            prev = json.loads(ident_path.read_text())
        except ValueError:
            prev = None
        if prev is not None:
            diff = [k for k in ident if prev.get(k) != ident[k]]
            if diff:
                raise CampaignError(f"{out} holds another campaign (it differs in {', '.join(diff)}): "
                                    "choose another --out to start a new one")
    ident_path.write_text(json.dumps({**ident, "samples": max(spec.samples, _prev_samples(ident_path))},
                                     indent=2) + "\n")
    store = ResultStore(out / RESULTS, result_schema(spec))
    existing = {(r["sample"], r["controller"]): r for r in store.read_rows()}
    attempts = {k: int(r.get("attempt") or 0) for k, r in existing.items()}
    samples = draw_samples(spec)
    tasks: list[dict[str, Any]] = []
    rows_by_key: dict[tuple[int, str], dict[str, Any]] = {}
    for s in samples:
        for c in spec.controllers:
            key = (s.index, c)
            old = existing.get(key)
            if old is not None and (old["status"] != "failed" or not retry_failed):
                rows_by_key[key] = old
                continue
            tasks.append({"sample": s.index, "controller": c, "seed": s.seed, "scenario": spec.scenario,
                          "overrides": run_overrides(spec, s, c), "mode": spec.mode, "keep": keep,
                          "run_dir": str((out / "samples" / f"{s.index:06d}-{c}").resolve()),
                          "values": dict(s.values), "replay": replay_command(spec, s, c),
                          "attempt": attempts.get(key, -1) + 1})
    skipped = len(rows_by_key)
    wall0 = time.perf_counter()
    interrupted = False
    cluster_info: dict[str, Any] = {}
    ran: list[dict[str, Any]] = []
    if tasks:
        client, cluster = _cluster(scheduler, workers)
        try:
            info = client.scheduler_info()
            ws = info.get("workers", {})
            cluster_info = {"scheduler": client.scheduler.address, "local": cluster is not None,
                            "workers": len(ws), "threads": sum(int(w.get("nthreads", 1)) for w in ws.values())}
            cluster_info["start_s"] = time.perf_counter() - wall0
            ran, interrupted, drive_s = _drive(client, tasks, task_fn, store, progress,
                                               f"campaign {Path(spec.scenario_shown or spec.scenario).stem}")
            cluster_info["flying_s"] = drive_s
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    for r in ran:
        rows_by_key[(r["sample"], r["controller"])] = r
    wall_s = time.perf_counter() - wall0
    store.compact()
    with_runs = out / "samples"
    if with_runs.is_dir() and not any(with_runs.iterdir()):
        with_runs.rmdir()
    rows = sorted(rows_by_key.values(), key=lambda r: (r["sample"], r["controller"]))
    summary = summarize_campaign(spec, rows, ran, wall_s, cluster_info, skipped=skipped, interrupted=interrupted,
                                 pending=len(tasks) - len(ran))
    (out / "summary.json").write_text(json.dumps(_json_safe(summary), indent=2, allow_nan=False) + "\n")
    if report:
        write_campaign_report(out, spec, rows, summary)
    code = 130 if interrupted else (1 if summary["failed"] else 0)
    return CampaignResult(out, summary, code, rows)


def _prev_samples(ident_path: Path) -> int:
    try:
        return int(json.loads(ident_path.read_text()).get("samples", 0))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0


def _drive(client: Any, tasks: list[dict[str, Any]], task_fn: Callable, store: ResultStore,
           progress: bool | None, label: str) -> tuple[list[dict[str, Any]], bool, float]:
    """Submit every task, stream the rows to the store as they finish; (rows, interrupted, wall s)."""
    from distributed import as_completed

    t0 = time.perf_counter()
    token = uuid.uuid4().hex[:8]
    futures = {}
    for t in tasks:
        payload = {k: v for k, v in t.items() if k not in ("values", "replay", "attempt")}
        fut = client.submit(task_fn, payload, key=f"quadlink-{t['sample']}-{t['controller']}-{token}", pure=False)
        futures[fut] = t
    bar = CampaignProgress(len(tasks), label, progress)
    done: list[dict[str, Any]] = []
    pending: list[dict[str, Any]] = []
    failed = 0
    last_flush = time.perf_counter()
    interrupted = False
    try:
        for fut in as_completed(list(futures)):
            t = futures[fut]
            try:
                row = fut.result()
                if not isinstance(row, dict):
                    raise TypeError(f"the task returned {type(row).__name__}, not a row")
            except Exception as exc:  # noqa: BLE001 - the worker died or the task raised outside its guard
                row = {"sample": t["sample"], "controller": t["controller"], "seed": t["seed"],
                       "status": "failed", "success": False,
                       "error": f"{type(exc).__name__}: {exc}".strip()[:2000]}
            row.update({k: v for k, v in t["values"].items()})
            row.update(sample=t["sample"], controller=t["controller"], seed=t["seed"], attempt=t["attempt"],
                       replay=t["replay"], finished_unix_s=time.time())
            if row.get("status") not in ("completed", "crashed"):
                row["status"] = "failed"
                failed += 1
            done.append(row)
            pending.append(row)
            now = time.perf_counter()
            if now - last_flush >= FLUSH_INTERVAL_S:
                store.append(pending)
                pending.clear()
                last_flush = now
            bar.update(len(done), failed)
    except KeyboardInterrupt:
        interrupted = True
        client.cancel(list(futures))
    finally:
        store.append(pending)
        bar.update(len(done), failed, force=True)
        bar.close()
    return done, interrupted, time.perf_counter() - t0


# ----------------------------------------------------------------------------- summary
def _stats(values: Sequence[float]) -> dict[str, float | None]:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p90": None, "p95": None, "p99": None, "max": None}
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
            "p90": float(np.percentile(a, 90)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def summarize_campaign(spec: CampaignSpec, rows: Sequence[Mapping[str, Any]], ran: Sequence[Mapping[str, Any]],
                       wall_s: float, cluster: Mapping[str, Any], *, skipped: int = 0, interrupted: bool = False,
                       pending: int = 0) -> dict[str, Any]:
    """summary.json: counts over runs (a run = one sample flown by one controller), throughput, statistics."""
    def count(rs, status):
        return sum(1 for r in rs if r.get("status") == status)

    per: dict[str, Any] = {}
    for c in spec.controllers:
        rs = [r for r in rows if r["controller"] == c]
        ok = [r for r in rs if r.get("status") in ("completed", "crashed")]
        per[c] = {"runs": len(rs), "completed": count(rs, "completed"), "crashed": count(rs, "crashed"),
                  "failed": count(rs, "failed"), "success": sum(1 for r in rs if r.get("success")),
                  "success_rate": (sum(1 for r in rs if r.get("success")) / len(rs)) if rs else None}
        for m in ("final_position_error_m", "rms_position_error_m", "peak_tilt_deg", "settling_time_s",
                  "max_position_error_after_settling_m"):
            per[c][m] = _stats([r.get(m) for r in ok])
    n_ran = len(ran)
    busy = sum((r.get("task_wall_s") or 0.0) for r in ran)
    flown = [r for r in ran if r.get("sim_s")]  # runs that failed before flying have no simulated time
    sim = sum(r["sim_s"] for r in flown)
    flying = float(cluster.get("flying_s") or wall_s)  # first submission to last result: no cluster start-up
    rate = n_ran / flying if flying > 0 and n_ran else None
    total_runs = spec.samples * len(spec.controllers)
    return {
        "scenario": spec.scenario_shown or spec.scenario, "scenario_file": spec.scenario, "mode": spec.mode,
        "seed": spec.seed, "controllers": list(spec.controllers), "vary": {k: d.text for k, d in spec.vary},
        "set": list(spec.overrides),
        "samples": spec.samples, "runs": total_runs, "recorded": len(rows),
        "completed": count(rows, "completed"), "crashed": count(rows, "crashed"), "failed": count(rows, "failed"),
        "success": sum(1 for r in rows if r.get("success")),
        "pending": pending, "skipped_already_done": skipped, "interrupted": interrupted,
        "wall_s": wall_s, "runs_this_invocation": n_ran,
        "throughput_runs_per_s": rate,
        "mean_run_wall_s": busy / n_ran if n_ran else None,
        "simulated_s_per_wall_s": sim / flying if flying > 0 and n_ran else None,
        "mean_simulated_s_per_run": sim / len(flown) if flown else None,
        "estimated_wall_s_per_1000_samples": (1000 * len(spec.controllers) / rate) if rate else None,
        "cluster": dict(cluster),
        "per_controller": per,
        "results": RESULTS,
    }


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


# ----------------------------------------------------------------------------- report
def _fmt_m(v: float | None) -> str:
    if v is None:
        return "n/a"
    return f"{1000 * v:.1f} mm" if abs(v) < 1 else f"{v:.2f} m"


def _fmt(v: float | None, unit: str = "", digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}{unit}"


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=90, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _histogram(out: Path, spec: CampaignSpec, rows: Sequence[Mapping[str, Any]]) -> str | None:
    data = {c: [r["final_position_error_m"] for r in rows if r["controller"] == c
                and r.get("status") in ("completed", "crashed") and r.get("final_position_error_m") is not None
                and r["final_position_error_m"] > 0] for c in spec.controllers}
    allv = [v for vs in data.values() for v in vs]
    if not allv:
        return None
    lo, hi = min(allv), max(allv)
    if hi <= lo:
        lo, hi = lo / 2, hi * 2
    bins = np.geomspace(lo, hi, max(5, min(40, int(math.sqrt(len(allv))) + 3)))
    fig = _figure(6.5, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    for c, vs in data.items():
        if vs:
            ax.hist(vs, bins=bins, histtype="step", linewidth=1.5, label=f"{c} ({len(vs)})")
    ax.set_xscale("log")
    from matplotlib.ticker import NullFormatter

    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("final position error [m]")
    ax.set_ylabel("runs")
    ax.set_title("final position error per controller (completed and crashed runs)")
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    name = "final_error_hist.png"
    fig.savefig(out / name)
    return name


def heatmap_keys(spec: CampaignSpec) -> list[str]:
    """The first two numeric varied keys (the heat map's axes)."""
    return [k for k, d in spec.vary if d.numeric][:2]


def _heatmap(out: Path, spec: CampaignSpec, rows: Sequence[Mapping[str, Any]]) -> str | None:
    keys = heatmap_keys(spec)
    if not keys or not rows:
        return None
    nb = int(max(2, min(10, round(math.sqrt(spec.samples / 3)))))

    def edges(k: str) -> np.ndarray:
        vals = np.array([float(r[k]) for r in rows if r.get(k) is not None], dtype=float)
        lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
        if hi <= lo:
            hi = lo + 1.0
        return np.linspace(lo, hi, nb + 1)

    ex = edges(keys[0])
    ey = edges(keys[1]) if len(keys) > 1 else None
    n = len(spec.controllers)
    fig = _figure(4.2 * n + 0.8, 3.8)
    im = None
    for j, c in enumerate(spec.controllers):
        ax = fig.add_subplot(1, n, j + 1)
        rs = [r for r in rows if r["controller"] == c and r.get(keys[0]) is not None]
        ix = np.clip(np.searchsorted(ex, [float(r[keys[0]]) for r in rs], side="right") - 1, 0, nb - 1)
        if ey is not None:
            iy = np.clip(np.searchsorted(ey, [float(r[keys[1]]) if r.get(keys[1]) is not None else np.nan
                                              for r in rs], side="right") - 1, 0, nb - 1)
        else:
            iy = np.zeros(len(rs), dtype=int)
        ny = nb if ey is not None else 1
        tot = np.zeros((ny, nb))
        ok = np.zeros((ny, nb))
        for r, a, b in zip(rs, ix, iy):
            tot[b, a] += 1
            ok[b, a] += 1 if r.get("success") else 0
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = np.where(tot > 0, ok / np.maximum(tot, 1), np.nan)
        yext = (ey[0], ey[-1]) if ey is not None else (0.0, 1.0)
        im = ax.imshow(np.ma.masked_invalid(rate), origin="lower", aspect="auto", vmin=0.0, vmax=1.0, cmap="RdYlGn",
                       extent=(ex[0], ex[-1], yext[0], yext[1]), interpolation="nearest")
        if nb * ny <= 100:
            cx = 0.5 * (ex[:-1] + ex[1:])
            cy = 0.5 * (ey[:-1] + ey[1:]) if ey is not None else np.array([0.5])
            for b in range(ny):
                for a in range(nb):
                    if tot[b, a]:
                        ax.text(cx[a], cy[b], f"{int(ok[b, a])}/{int(tot[b, a])}", ha="center", va="center",
                                fontsize=7)
        ax.set_xlabel(keys[0])
        ax.set_ylabel(keys[1] if ey is not None else "")
        if ey is None:
            ax.set_yticks([])
        ax.set_title(f"{c}: success rate")
    if im is not None:
        fig.colorbar(im, ax=fig.axes, shrink=0.85, label="success rate")
    name = "success_heatmap.png"
    fig.savefig(out / name)
    return name


def _worst(rows: Sequence[Mapping[str, Any]], k: int = 10) -> list[Mapping[str, Any]]:
    """Failed runs first, then crashed, then the largest final position error."""
    def rank(r):
        st = r.get("status")
        e = r.get("final_position_error_m")
        return (0 if st == "failed" else 1 if st == "crashed" else 2 if not r.get("success") else 3,
                -(e if e is not None else math.inf))

    return sorted(rows, key=rank)[:k]


def write_campaign_report(out: Path, spec: CampaignSpec, rows: Sequence[Mapping[str, Any]],
                          summary: Mapping[str, Any]) -> Path:
    """DIR/report.md with its two figures."""
    hist = heat = None
    notes: list[str] = []
    try:
        hist = _histogram(out, spec, rows)
    except Exception as e:  # noqa: BLE001 - a figure costs a line of the report, never the report
        notes.append(f"histogram not drawn: {type(e).__name__}: {e}")
    try:
        heat = _heatmap(out, spec, rows)
    except Exception as e:  # noqa: BLE001
        notes.append(f"heat map not drawn: {type(e).__name__}: {e}")
    s = summary
    L: list[str] = [f"# Campaign: {s['scenario']}", ""]
    L.append(f"{s['samples']} samples x {len(spec.controllers)} controller(s) = {s['runs']} runs "
             f"({spec.mode}), seed {spec.seed}. Varied:")
    L.append("")
    for k, d in spec.vary:
        L.append(f"- `{k}` ~ `{d.text}`")
    if spec.overrides:
        L.append(f"- fixed for every run: {', '.join(f'`{o}`' for o in spec.overrides)}")
    L.append("")
    tail = "; interrupted" if s["interrupted"] else ""
    if s["pending"]:
        tail += f", {s['pending']} runs not flown"
    L.append(f"Recorded {s['recorded']} runs: {s['completed']} completed, {s['crashed']} crashed (vehicle), "
             f"{s['failed']} failed (software or input){tail}. "
             "Success = the run completed and every expectation of the scenario's `expect:` block held.")
    L.append("")
    L.append("| controller | runs | success rate | crashed | failed | final error p50 | p90 | p99 | max "
             "| RMS error p50 | peak tilt p50 / max |")
    L.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for c, p in s["per_controller"].items():
        fe, re_, tl = p["final_position_error_m"], p["rms_position_error_m"], p["peak_tilt_deg"]
        sr = "n/a" if p["success_rate"] is None else f"{100 * p['success_rate']:.1f} %"
        L.append(f"| {c} | {p['runs']} | {sr} | {p['crashed']} | {p['failed']} | {_fmt_m(fe['p50'])} | "
                 f"{_fmt_m(fe['p90'])} | {_fmt_m(fe['p99'])} | {_fmt_m(fe['max'])} | {_fmt_m(re_['p50'])} | "
                 f"{_fmt(tl['p50'], '°', 1)} / {_fmt(tl['max'], '°', 1)} |")
    L.append("")
    # cost at the measured rate
    cl = s.get("cluster") or {}
    if s["runs_this_invocation"]:
        rate = s["throughput_runs_per_s"]
        per_worker = s["mean_run_wall_s"]
        L.append("## Cost")
        L.append("")
        flying = cl.get("flying_s") or s["wall_s"]
        L.append(f"This invocation flew {s['runs_this_invocation']} runs in {flying:.1f} s on "
                 f"{cl.get('workers', '?')} worker(s) ({'local cluster' if cl.get('local') else cl.get('scheduler')}"
                 f"{', started in %.1f s' % cl['start_s'] if cl.get('start_s') is not None else ''}): "
                 f"{rate:.3f} runs/s, {per_worker:.2f} s of a worker per run (flown runs: "
                 f"{_fmt(s['mean_simulated_s_per_run'], ' simulated s', 1)} each), "
                 f"{_fmt(s['simulated_s_per_wall_s'], '', 2)} simulated seconds per wall second in all.")
        est = s["estimated_wall_s_per_1000_samples"]
        sim_rate = s["simulated_s_per_wall_s"]
        if est and sim_rate:
            L.append("")
            L.append(f"At that rate 1,000 samples of this campaign ({len(spec.controllers)} controller(s)) take "
                     f"**{est / 60:.1f} min**. At the same simulated-seconds rate, 1,000 runs of the 20 s paper "
                     f"scenario would take about {20_000 / sim_rate / 60:.0f} min (issue 9's target: under 2 min "
                     "on 2 cores); runs shorter than 20 s carry their fixed cost (start-up, summary) over fewer "
                     "simulated seconds, so for them this overestimates.")
        L.append("")
    L.append("## Distributions")
    L.append("")
    if hist:
        L.append(f"![final position error per controller]({hist})")
    else:
        L.append("No completed run with a final position error: no histogram.")
    L.append("")
    keys = heatmap_keys(spec)
    if heat:
        what = f"`{keys[0]}` x `{keys[1]}`" if len(keys) > 1 else f"`{keys[0]}` (one numeric varied key)"
        L.append(f"Success rate over {what}, per controller (cells: successes/runs):")
        L.append("")
        L.append(f"![success heat map]({heat})")
    else:
        L.append("No numeric varied parameter: no heat map.")
    L.append("")
    for n in notes:
        L.append(f"- {n}")
    L.append("## Worst runs")
    L.append("")
    L.append("Failed runs first, then crashes, then the largest final position error. Each command flies the run "
             "again on its own (with its report and figures).")
    L.append("")
    for r in _worst(rows):
        vals = ", ".join(f"{k} = {yaml_text(r.get(k))}" for k, _ in spec.vary)
        err = r.get("error")
        L.append(f"- sample {r['sample']} / {r['controller']}: **{r['status']}**"
                 f"{'' if r.get('success') else ' (not a success)'}, final error "
                 f"{_fmt_m(r.get('final_position_error_m'))}, peak tilt {_fmt(r.get('peak_tilt_deg'), '°', 1)}; {vals}"
                 + (f"; error: `{str(err)[:300]}`" if err else ""))
        L.append("")
        L.append(f"      {r.get('replay') or ''}")
        L.append("")
    L.append(f"Every run: `{RESULTS}` (Parquet; `pandas.read_parquet('{RESULTS}')`), statistics: `summary.json`.")
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n", encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario YAML file (may hold a campaign: block)")
    p.add_argument("--samples", type=int, default=None, help="number of parameter draws")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=DIST",
                   help="a varied scenario value: KEY=uniform(A,B) | normal(M,S) | loguniform(A,B) | randint(A,B) "
                        "| choice(a,b,...) (repeatable)")
    p.add_argument("--controllers", default=None, help="comma-separated: robust,nominal,px4_pid (default robust)")
    p.add_argument("--seed", type=int, default=None, help="campaign seed (default 0): same seed, same samples")
    p.add_argument("--mode", choices=MODES, default=None, help="inprocess (default) or mock (the MAVLink chain)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override a scenario value for every run (repeatable)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="an existing Dask scheduler (default: a local cluster, one worker per core)")
    p.add_argument("--workers", type=int, default=None, help="local cluster size (default: every core)")
    p.add_argument("--out", required=True, help="campaign directory (rerun with the same one to resume)")
    p.add_argument("--keep", action="store_true", help="keep each run's directory under DIR/samples/")
    p.add_argument("--retry-failed", action="store_true", help="fly the failed runs of DIR again")
    p.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="quadlink campaign", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(list(argv) if argv is not None else None)
    from .scenario import ScenarioError

    out = Path(args.out)
    try:
        spec = build_spec(args.scenario, out, samples=args.samples, vary=args.vary, controllers=args.controllers,
                          seed=args.seed, mode=args.mode, overrides=args.overrides)
        if args.workers is not None and args.workers < 1:
            raise CampaignError(f"--workers: expected an integer >= 1, found {args.workers}")
        res = run_campaign(spec, out, scheduler=args.scheduler, workers=args.workers, keep=args.keep,
                           retry_failed=args.retry_failed, progress=False if args.no_progress else None)
    except (CampaignError, ScenarioError) as e:
        print(f"quadlink campaign: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        print(f"quadlink campaign: {args.scenario}: {e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:  # before the runs started (cluster start-up); once they run, a summary is written
        print("quadlink campaign: interrupted", file=sys.stderr)
        return 130
    s = res.summary
    rate = s["throughput_runs_per_s"]
    print(f"{s['scenario']}: {s['recorded']}/{s['runs']} runs recorded ({s['completed']} completed, "
          f"{s['crashed']} crashed, {s['failed']} failed; {s['skipped_already_done']} already done), "
          f"{s['wall_s']:.1f} s" + (f", {rate:.3f} runs/s" if rate else ""))
    for c, pc in s["per_controller"].items():
        sr = "n/a" if pc["success_rate"] is None else f"{100 * pc['success_rate']:.1f} %"
        print(f"  {c}: success {sr}, final error p50 {_fmt_m(pc['final_position_error_m']['p50'])}, "
              f"p99 {_fmt_m(pc['final_position_error_m']['p99'])}")
    print(f"report: {res.out_dir / 'report.md'}")
    return res.exit_code


if __name__ == "__main__":
    sys.exit(main())
