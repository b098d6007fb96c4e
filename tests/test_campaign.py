"""``quadlink campaign``: seeded draws, every run recorded (failures too), results streamed, resumable.

A tiny campaign of the CI scenario (1 s flights) on a 2-worker local Dask
cluster: the rows of results.parquet are exactly the drawn samples; a drawn
value the scenario rejects (a negative mass factor) is a failed row with the
loader's message, and the campaign goes on; a rerun into the same directory
flies only what is missing; a worker process that dies costs its run, not
the campaign.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import cloudpickle
import pyarrow.parquet as pq
import pytest

from bridge import campaign as cp
from bridge.campaign import CampaignError, Distribution, ResultStore, build_spec, draw_samples, run_campaign

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = str(ROOT / "scenarios" / "ci_smoke.yaml")
VARY = ["wind.speed_kmh=uniform(0, 30)", "variations.m=choice(1.0, -1.0)"]

# The crash test's task is defined here; Dask workers cannot import this file, so it travels by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])


@pytest.fixture(scope="module")
def scheduler():
    """An existing 2-worker cluster, configured as the campaign configures its own (cp.DASK_CONFIG)."""
    cluster = cp.local_cluster(2)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def _seed_with_some_invalid(tmp: Path, n: int) -> int:
    """A campaign seed whose first n samples hold both valid and invalid (m = -1) draws."""
    for seed in range(100):
        spec = build_spec(SCENARIO, tmp, samples=n, vary=VARY, seed=seed, overrides=["duration_s=1"])
        bad = sum(1 for s in draw_samples(spec) if dict(s.values)["variations.m"] == -1.0)
        if 1 <= bad <= n - 2:
            return seed
    raise AssertionError("no seed found")


def test_the_same_seed_draws_the_same_samples_and_more_samples_extend_them(tmp_path: Path) -> None:
    a = draw_samples(build_spec(SCENARIO, tmp_path, samples=5, vary=VARY, seed=7))
    b = draw_samples(build_spec(SCENARIO, tmp_path, samples=8, vary=VARY, seed=7))
    c = draw_samples(build_spec(SCENARIO, tmp_path, samples=5, vary=VARY, seed=8))
    assert a == b[:5]
    assert a != c
    assert len({s.seed for s in b}) == 8  # every sample has its own run seed
    for s in b:
        v = dict(s.values)
        assert 0.0 <= v["wind.speed_kmh"] <= 30.0 and v["variations.m"] in (1.0, -1.0)


def test_bad_input_is_refused_before_any_run(tmp_path: Path) -> None:
    with pytest.raises(CampaignError, match="not a key path"):
        build_spec(SCENARIO, tmp_path, samples=2, vary=["wind.speeed_kmh=uniform(0,1)"])
    with pytest.raises(CampaignError, match="A <= B"):
        Distribution.parse("uniform(3, 1)")
    with pytest.raises(CampaignError, match="set by the campaign"):
        build_spec(SCENARIO, tmp_path, samples=2, vary=["seed=randint(0, 9)"])
    assert cp.main([SCENARIO, "--samples", "2", "--vary", "wind.speed_kmh=gauss(0,1)", "--out", str(tmp_path)]) == 2
    assert not (tmp_path / "results.parquet").exists()


def test_a_value_is_replayed_exactly_by_the_set_text() -> None:
    for v in (1e-05, 0.1 + 0.2, -3.0, 7, True, "paper_gust", 2.5e20):
        assert cp.yaml.safe_load(cp.yaml_text(v)) == v and type(cp.yaml.safe_load(cp.yaml_text(v))) is type(v)


def test_campaign_records_every_run_and_resumes(tmp_path: Path, scheduler: str) -> None:
    out = tmp_path / "camp"
    n = 5
    seed = _seed_with_some_invalid(tmp_path, n + 1)
    args = [SCENARIO, "--samples", str(n), "--seed", str(seed), "--set", "duration_s=1", "--workers", "2",
            "--no-progress", "--out", str(out)]
    for v in VARY:
        args += ["--vary", v]
    code = cp.main(args)  # the default path: its own local cluster, closed at the end
    spec = build_spec(SCENARIO, out, samples=n, vary=VARY, seed=seed, overrides=["duration_s=1"])
    draws = {s.index: s for s in draw_samples(spec)}
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert sorted(r["sample"] for r in rows) == list(range(n))
    n_bad = 0
    for r in rows:
        s = draws[r["sample"]]
        vals = dict(s.values)
        assert r["controller"] == "robust" and r["seed"] == s.seed
        assert r["wind.speed_kmh"] == vals["wind.speed_kmh"] and r["variations.m"] == vals["variations.m"]
        assert r["replay"].startswith(f"quadlink run {SCENARIO} --controller robust --seed {s.seed}")
        if vals["variations.m"] < 0:  # rejected by the scenario loader: recorded, with its message
            n_bad += 1
            assert r["status"] == "failed" and not r["success"]
            assert "variations.m" in r["error"] and r["final_position_error_m"] is None
        else:
            assert r["status"] == "completed", r["error"]
            assert math.isfinite(r["final_position_error_m"]) and r["sim_s"] == pytest.approx(1.0)
    assert code == 1  # some runs failed
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["samples"], summary["completed"] + summary["crashed"], summary["failed"]) == (n, n - n_bad, n_bad)
    assert summary["wall_s"] > 0 and summary["per_controller"]["robust"]["runs"] == n
    assert summary["per_controller"]["robust"]["final_position_error_m"]["n"] == n - n_bad
    report = (out / "report.md").read_text()
    assert "quadlink run" in report and (out / "final_error_hist.png").is_file()
    assert (out / "success_heatmap.png").is_file()
    assert not (out / "samples").exists()  # per-run directories are removed (no --keep)

    # Rerun with one more sample, on an existing cluster (--scheduler): only sample n flies.
    spec6 = build_spec(SCENARIO, out, samples=n + 1, vary=VARY, seed=seed, overrides=["duration_s=1"])
    res = run_campaign(spec6, out, scheduler=scheduler, progress=False, report=False)
    assert res.summary["runs_this_invocation"] == 1 and res.summary["skipped_already_done"] == n
    rows6 = pq.read_table(out / "results.parquet").to_pylist()
    assert sorted(r["sample"] for r in rows6) == list(range(n + 1))
    same = {r["sample"]: r for r in rows6}
    for r in rows:  # the finished rows are kept as they were
        assert same[r["sample"]]["finished_unix_s"] == r["finished_unix_s"]
    # Nothing left to fly: no cluster is even contacted.
    again = run_campaign(spec6, out, scheduler="tcp://127.0.0.1:9", progress=False, report=False)
    assert again.summary["runs_this_invocation"] == 0


def _dies_on_sample_1(task):
    if task["sample"] == 1:
        os._exit(3)  # the worker process dies mid-run, as a segfault would
    return {"sample": task["sample"], "controller": task["controller"], "seed": task["seed"],
            "status": "completed", "success": True, "final_position_error_m": 0.001, "sim_s": 1.0}


def test_a_run_that_kills_its_worker_is_a_failed_row_and_the_campaign_goes_on(tmp_path: Path,
                                                                               scheduler: str) -> None:
    spec = build_spec(SCENARIO, tmp_path, samples=4, vary=VARY[:1], seed=1)
    res = run_campaign(spec, tmp_path / "c", scheduler=scheduler, progress=False, task_fn=_dies_on_sample_1,
                       report=False)
    rows = {r["sample"]: r for r in pq.read_table(tmp_path / "c" / "results.parquet").to_pylist()}
    assert sorted(rows) == [0, 1, 2, 3]
    assert rows[1]["status"] == "failed" and "KilledWorker" in rows[1]["error"]
    assert all(rows[i]["status"] == "completed" for i in (0, 2, 3))
    assert res.summary["failed"] == 1 and res.exit_code == 1


def test_results_are_readable_with_a_part_half_written(tmp_path: Path) -> None:
    spec = build_spec(SCENARIO, tmp_path, samples=2, vary=VARY[:1])
    store = ResultStore(tmp_path / "results.parquet", cp.result_schema(spec))
    store.append([{"sample": 0, "controller": "robust", "seed": 1, "status": "completed", "attempt": 0}])
    (tmp_path / "results.parquet" / ".part-000001.999.tmp").write_bytes(b"PAR1 cut off by a crash")
    store.append([{"sample": 0, "controller": "robust", "seed": 1, "status": "failed", "attempt": 1},
                  {"sample": 1, "controller": "robust", "seed": 2, "status": "completed", "attempt": 0}])
    assert pq.read_table(tmp_path / "results.parquet").num_rows == 3  # the whole dataset, the temp file ignored
    rows = store.read_rows()  # the newest attempt of each run
    assert [(r["sample"], r["status"]) for r in rows] == [(0, "failed"), (1, "completed")]
    store.compact()
    assert len(store.parts()) == 1 and [r["status"] for r in store.read_rows()] == ["failed", "completed"]
