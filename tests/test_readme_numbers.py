"""The README's headline numbers are what the code measures: the Section 5.2 run, flown here once.

The README states the robust controller's row of the 5.2 table and the
robust-run figures below it; this test flies ``scenarios/paper_simulink.yaml``
in process (20 s, ~8 s of wall time) and compares each stated number with the
measured one within the tolerance given in ``TOLERANCES`` (relative, or
absolute where the README rounds to few digits). A change of the code that
moves a headline number beyond it fails here until the README says so; a
README edit that misstates one fails too.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bridge.runner import run_inprocess
from bridge.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")

# column header of the README's 5.2 table -> (summary metric, unit scale to the README's unit, tolerance)
# tolerance: ("rel", r) |measured - stated| <= r * stated; ("abs", a) in the README's unit.
TOLERANCES: dict[str, tuple[str, float, tuple[str, float]]] = {
    "final error": ("final_position_error_m", 1e3, ("abs", 0.02)),  # stated to 0.01 mm
    "RMS error": ("rms_position_error_m", 1e3, ("rel", 0.05)),
    "RMS to the raw step": ("rms_position_error_raw_m", 1e3, ("rel", 0.02)),
    "settling (2 %)": ("settling_time_s", 1.0, ("abs", 0.02)),
    "reference settles": ("reference_settling_time_s", 1.0, ("abs", 0.02)),
    "lag": ("settling_lag_s", 1e3, ("abs", 10.0)),  # ms
    "peak tilt": ("peak_tilt_deg", 1.0, ("abs", 0.2)),
    "motor saturation": ("saturation_time_s", 1.0, ("abs", 0.01)),
}
# figures stated in the text under the table: pattern -> (metric, scale, tolerance)
TEXT_FIGURES: dict[str, tuple[str, float, tuple[str, float]]] = {
    r"motor-speed tracking RMS\s+([0-9.]+)\s+rad/s": ("rms_motor_speed_error_rad_s", 1.0, ("rel", 0.1)),
    r"current tracking RMS\s+([0-9.]+)\s+A": ("rms_current_error_A", 1.0, ("rel", 0.15)),
    r"after 2 s\):\s+x ([0-9.]+)": ("estimator_rms_error_x", 1.0, ("rel", 0.1)),
    r"after 2 s\):\s+x [0-9.]+,\s+y ([0-9.]+)": ("estimator_rms_error_y", 1.0, ("rel", 0.1)),
    r"after 2 s\):\s+x [0-9.]+,\s+y [0-9.]+,\s+z ([0-9.]+)": ("estimator_rms_error_z", 1.0, ("rel", 0.1)),
}


def _number(cell: str) -> float:
    m = re.search(r"-?[0-9]+(?:\.[0-9]+)?", cell)
    assert m, f"no number in README cell {cell!r}"
    return float(m.group(0))


def readme_robust_row() -> dict[str, str]:
    """The robust row of the README's 5.2 table, by column header."""
    lines = README.splitlines()
    for k, line in enumerate(lines):
        if line.startswith("| controller |") and k + 2 < len(lines) and lines[k + 2].startswith("| robust"):
            head = [c.strip() for c in line.strip("|").split("|")]
            row = [c.strip() for c in lines[k + 2].strip("|").split("|")]
            assert len(head) == len(row), (head, row)
            return dict(zip(head, row))
    raise AssertionError("README: no 5.2 table with a robust row found")


def _close(measured: float, stated: float, tol: tuple[str, float]) -> bool:
    kind, t = tol
    return abs(measured - stated) <= (t * abs(stated) if kind == "rel" else t)


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    sc = load_scenario(ROOT / "scenarios" / "paper_simulink.yaml")
    res = run_inprocess(sc, tmp_path_factory.mktemp("paper_simulink"), progress=False, write_report=False)
    assert res.summary["status"] == "completed"
    return res.summary


def test_readme_states_every_pinned_column():
    row = readme_robust_row()
    assert set(TOLERANCES) <= set(row), f"README 5.2 table lacks {set(TOLERANCES) - set(row)}"
    for pattern in TEXT_FIGURES:
        assert re.search(pattern, README), f"README no longer states {pattern!r}"


def test_readme_headline_numbers_are_measured(paper_run):
    row = readme_robust_row()
    wrong = []
    for col, (metric, scale, tol) in TOLERANCES.items():
        stated, measured = _number(row[col]), paper_run[metric] * scale
        if not _close(measured, stated, tol):
            wrong.append(f"{col}: README {row[col]!r}, measured {measured:.4g} ({metric}, tolerance {tol})")
    for pattern, (metric, scale, tol) in TEXT_FIGURES.items():
        stated, measured = float(re.search(pattern, README).group(1)), paper_run[metric] * scale
        if not _close(measured, stated, tol):
            wrong.append(f"{pattern}: README {stated}, measured {measured:.4g} ({metric}, tolerance {tol})")
    assert not wrong, "README headline numbers off:\n" + "\n".join(wrong)
    assert paper_run["pass"], "the 5.2 run fails its own expectations"
