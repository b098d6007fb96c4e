"""The compiled closed loop flies the same flight as the Python objects, to numerical precision.

bridge.compiled_loop runs the scenario's own objects' state in one numba
kernel; bridge.runner's Python loop steps the objects one call at a time.
Both write the same log. The kernels repeat the Python operations in the
same order, so the logs are expected to be bit-identical; the bound the
tests hold them to is 1e-9 relative on every column, every row (a few ulp
grown by 20 s of closed loop would stay far below it; a wrong sign, term or
order of updates would not).
"""

from pathlib import Path

import numpy as np
import pytest

from bridge.logging import read_log
from bridge.runner import run_inprocess, with_controller
from bridge.scenario import load_scenario
from sim.jit import JIT_ENABLED

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "scenarios"
RTOL = 1e-9

pytestmark = pytest.mark.skipif(not JIT_ENABLED, reason="QUADLINK_NO_JIT=1: no compiled loop to compare")


def both(tmp_path: Path, scenario, name: str):
    py = run_inprocess(scenario, tmp_path / f"{name}-python", progress=False, write_report=False, compiled=False)
    cc = run_inprocess(scenario, tmp_path / f"{name}-compiled", progress=False, write_report=False, compiled=True)
    assert py.summary["loop"] == "python"
    assert cc.summary["loop"] == "compiled"
    return py, cc


def assert_same_log(py, cc) -> float:
    """Every column of the two logs equal within RTOL (NaN where the other is NaN); returns the worst."""
    a, b = read_log(py.out_dir / "log.f64"), read_log(cc.out_dir / "log.f64")
    assert list(a) == list(b)
    assert len(a["t_s"]) == len(b["t_s"]) > 0
    worst = 0.0
    for col in a:
        x, y = a[col], b[col]
        assert np.array_equal(np.isnan(x), np.isnan(y)), col
        assert np.array_equal(np.isinf(x), np.isinf(y)) and np.array_equal(x[np.isinf(x)], y[np.isinf(y)]), col
        m = np.isfinite(x)
        scale = max(1.0, float(np.max(np.abs(x[m])))) if m.any() else 1.0
        err = float(np.max(np.abs(x[m] - y[m]))) / scale if m.any() else 0.0
        assert err <= RTOL, f"{col}: relative difference {err:.3g}"
        worst = max(worst, err)
    for key in ("status", "crash_reason", "exit_code"):
        assert py.summary.get(key) == cc.summary.get(key), key
    for key in ("final_position_error_m", "rms_position_error_m", "peak_tilt_deg"):
        assert py.summary.get(key) == pytest.approx(cc.summary.get(key), rel=RTOL, nan_ok=True), key
    return worst


def test_the_paper_scenario_agrees_over_its_whole_flight(tmp_path):
    """Section 5.2 as `make run` flies it: robust outer loop, robust ESC law, the paper's gust, sensors."""
    sc = load_scenario(SCEN / "paper_simulink.yaml")
    py, cc = both(tmp_path, sc, "paper")
    assert py.summary["status"] == cc.summary["status"] == "completed"
    assert assert_same_log(py, cc) <= RTOL
    assert cc.summary["duration_s"] == py.summary["duration_s"] == pytest.approx(20.0)


@pytest.mark.parametrize("controller", ["nominal", "px4_pid"])
def test_the_other_controllers_agree(tmp_path, controller):
    sc = with_controller(load_scenario(SCEN / "paper_simulink.yaml", ["duration_s=6"]), controller)
    py, cc = both(tmp_path, sc, controller)
    assert_same_log(py, cc)


@pytest.mark.parametrize("name, overrides", [
    ("paper_simulink_paper_law.yaml", ["duration_s=4"]),
    ("waypoints_square.yaml", ["duration_s=6"]),
    ("strong_wind.yaml", ["duration_s=4"]),
    ("ci_smoke.yaml", ["wind.model=dryden", "wind.speed_kmh=30"]),
])
def test_scenario_variants_agree(tmp_path, name, overrides):
    sc = load_scenario(SCEN / name, overrides)
    py, cc = both(tmp_path, sc, name)
    assert_same_log(py, cc)


@pytest.mark.parametrize("overrides", [
    # A battery too weak to hover (1 V): released at 5 m the vehicle falls and hits the ground hard.
    ["initial.position_m=[0.0,0.0,5.0]", "vehicle.battery.voltage_V=1.0"],
    # Released upside down-ish: the tilt limit ends the flight.
    ["initial.position_m=[0.0,0.0,5.0]", "initial.euler_rad=[1.4,0.0,0.0]", "ground.max_tilt_deg=60"],
])
def test_a_crash_ends_both_runs_at_the_same_step_with_the_same_reason(tmp_path, overrides):
    sc = load_scenario(SCEN / "ci_smoke.yaml", ["duration_s=3", *overrides])
    py, cc = both(tmp_path, sc, "crash")
    assert py.summary["status"] == cc.summary["status"] == "crashed"
    assert py.summary["crash_reason"] == cc.summary["crash_reason"]
    assert py.summary["duration_s"] == cc.summary["duration_s"] < 3.0
    assert_same_log(py, cc)


def test_a_chunked_run_equals_one_long_chunk(tmp_path):
    """Rows streamed chunk by chunk (noise topped up between calls) give the same log as big chunks."""
    from bridge import compiled_loop

    sc = load_scenario(SCEN / "paper_simulink.yaml", ["duration_s=2"])
    a = run_inprocess(sc, tmp_path / "a", progress=False, write_report=False, compiled=True)
    orig = compiled_loop.CompiledLoop.run
    try:
        compiled_loop.CompiledLoop.run = lambda self, log, progress=None: orig(self, log, progress, chunk_rows=7)
        b = run_inprocess(sc, tmp_path / "b", progress=False, write_report=False, compiled=True)
    finally:
        compiled_loop.CompiledLoop.run = orig
    assert (a.out_dir / "log.f64").read_bytes() == (b.out_dir / "log.f64").read_bytes()


def test_ctrl_c_between_chunks_keeps_every_row_flown(tmp_path, monkeypatch):
    """An interrupt that lands after a chunk was flown but before it was written loses none of its rows."""
    from bridge import compiled_loop

    orig_step = compiled_loop.CompiledLoop.step_chunk
    calls = [0]

    def step_then_interrupt(self, max_rows, LOGB):
        rows = orig_step(self, max_rows, LOGB)
        calls[0] += max_rows > 0  # not the compile-only call
        if calls[0] == 3:
            raise KeyboardInterrupt
        return rows

    orig_run = compiled_loop.CompiledLoop.run
    monkeypatch.setattr(compiled_loop.CompiledLoop, "run",
                        lambda self, log, progress=None: orig_run(self, log, progress, chunk_rows=100))
    monkeypatch.setattr(compiled_loop.CompiledLoop, "step_chunk", step_then_interrupt)
    sc = load_scenario(SCEN / "paper_simulink.yaml", ["duration_s=2"])
    res = run_inprocess(sc, tmp_path / "r", progress=False, write_report=False, compiled=True)
    assert res.summary["status"] == "interrupted" and res.exit_code == 130
    t = read_log(tmp_path / "r" / "log.f64")["t_s"]
    assert len(t) == 301  # three chunks of 100 rows, then the pending row
    assert np.allclose(np.diff(t), 1e-3)
