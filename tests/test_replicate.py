"""The replication (``quadlink replicate``): what it flies is what its commands fly, what it says is tied to keys.

The end-to-end check flies three experiments in quick mode (4 s each, 5.3
through the mock autopilot) and reads the document back: every paper figure
4-15 beside its caption, the 5.3 path named, the estimator difference of
Fig. 13 found with the printed gains and gone with the tuned ones.
"""

from __future__ import annotations

import dataclasses
import shlex

import numpy as np
import pytest

from bridge import replicate as rp
from bridge.cli import _load, _parser, main
from bridge.scenario import load_scenario


def _strip(sc):
    return dataclasses.replace(sc, source_path="")


def test_each_experiments_command_flies_exactly_the_scenario_it_ran():
    for exp in rp.plan() + rp.plan(px4_launcher="/some/px4-sitl", quick=True):
        argv = shlex.split(exp.command().replace("QUADLINK_PX4_SITL=<launcher> ", ""))
        assert argv[:2] == ["quadlink", "run"]
        args = _parser().parse_args(argv[1:])
        assert args.mode == exp.mode
        via_cli = _load(args)  # as `quadlink run` loads it (relative path, from the repository root)
        via_replicate = load_scenario(str(rp.REPO / exp.scenario), exp.overrides())
        assert _strip(via_cli) == _strip(via_replicate), exp.key


def test_plan_covers_the_papers_experiments_and_says_where_5_3_flies():
    keys = [e.key for e in rp.plan()]
    assert keys[:3] == ["5.2-robust", "5.2-nominal", "5.2-px4_pid"]
    assert {"5.3", "sens-printed-ki", "sens-paper-law", "sens-paper-law-no-hold", "sens-tuned-esc"} <= set(keys)
    assert next(e for e in rp.plan() if e.key == "5.3").mode == "mock"
    px4 = next(e for e in rp.plan(px4_launcher="/x/px4-sitl") if e.key == "5.3")
    assert px4.mode == "px4" and "PX4 v1.13" in px4.title
    # the printed k_i row is the brief's --set trio, in a file
    ki = load_scenario(str(rp.REPO / "scenarios/paper_simulink_printed_ki.yaml")).motor_loop
    assert (ki.k_i, ki.k0_i, ki.k0_omega) == (1.0, 1.0, 1.0)
    law = load_scenario(str(rp.REPO / "scenarios/paper_simulink_paper_law.yaml")).controller.outer
    from controllers.gains import LargeSignalGains

    assert law.large_signal == LargeSignalGains.linear() and law.ground_hold
    assert not load_scenario(str(rp.REPO / "scenarios/paper_simulink_paper_law_no_hold.yaml")).controller.outer.ground_hold


def test_every_reading_is_held_by_a_scenario_key_that_exists():
    cache = {}
    for rd in rp.READINGS:
        sc = cache.setdefault(rd.scenario, load_scenario(str(rp.REPO / rd.scenario)))
        for key in rd.keys:
            if key:
                rp.scenario_value(sc, key)  # KeyError if a key was renamed
    with pytest.raises(KeyError):
        rp.scenario_value(cache["scenarios/paper_simulink.yaml"], "controller.outer.x.k9")
    assert set(rp.CAPTIONS) == set(rp.CLAIMS) == set(rp.FIGURE_FILES) == set(range(4, 16))


def test_the_rebuilt_speed_reference_is_the_one_the_esc_law_tracks():
    """bridge.replicate.prefiltered_reference against the law's own prefilter state, in the simulator."""
    from bridge.runner import build_simulator

    # Rotors spinning at 400 rad/s from the start and small steps about it: the law never saturates, so
    # its anti-windup (which moves r onto the rotor, not rebuilt offline) stays out of the way.
    sc = load_scenario(str(rp.REPO / "scenarios/paper_simulink.yaml"), ["wind.model=none",
                                                                       "initial.rotor_speed_rad_s=400.0"])
    sim = build_simulator(sc, with_sensors=False)
    rng = np.random.default_rng(1)
    n, period = 300, sc.rates.controller_period_us
    u = 400.0 / 850.0 + 0.002 * rng.standard_normal((n, 4)).cumsum(axis=0)  # a wandering staircase near hover
    r_law = np.zeros((n, 4))
    for k in range(n):
        r_law[k] = sim.esc_law.omega_ref_filtered_rad_s[0]
        sim.set_actuators(np.clip(u[k], 0.0, 1.0), armed=True)
        sim.advance(period)
    omega_max = sc.vehicle.motor.omega_max_rad_s
    ticks = period // sc.rates.esc_period_us
    bw = sc.motor_loop.reference_filter_rad_s
    assert not sim.truth.voltage_saturated.any()
    for i in range(4):
        cmd = np.clip(u[:, i], 0, 1) * omega_max
        # At ESC rate: the law's r at its tick j followed the command held over the tick before; what
        # we read after step k-1 is its r at tick 8k - 1.
        r_tick = rp.prefiltered_reference(np.repeat(cmd, ticks), 400.0, bw, sc.rates.esc_period_us * 1e-6)
        np.testing.assert_allclose(r_tick[ticks - 1::ticks][:n - 1], r_law[1:, i], rtol=0, atol=1e-9 * omega_max)
        # At the log's rate (what bridge.replicate uses): the r the law computes at its first tick of step k
        r_row = rp.prefiltered_reference(cmd, 400.0, bw, period * 1e-6)
        np.testing.assert_allclose(r_row[1:], r_tick[ticks::ticks][:n - 1], rtol=0, atol=1e-9 * omega_max)
        assert np.ptp(r_row) > 5.0  # the staircase did move the reference


def test_quick_replication_writes_every_figure_beside_its_caption(tmp_path):
    messages: list[str] = []
    res = rp.run_replication(tmp_path, quick=True, only=("5.2-robust", "5.3", "sens-tuned-esc"), progress=False,
                             say=messages.append)
    assert res.exit_code == 0 and not res.px4
    doc = res.document.read_text(encoding="utf-8")
    for n in range(4, 16):
        assert f"### Figure {n}" in doc and rp.CAPTIONS[n] in doc
    assert "**the mock autopilot**, not PX4" in doc  # says which autopilot flew 5.3
    assert "quadlink run scenarios/paper_px4.yaml --set duration_s=4 --mode mock" in doc
    assert "quick" in doc and "not a replication" in doc
    for key in ("fig04_wind", "fig06b_raw_target", "fig13_14_printed_vs_tuned", "fig15_position_5_3"):
        assert (tmp_path / "figures" / f"{key}.png").is_file(), key
    assert (tmp_path / "figures" / "tuned_esc" / "fig13_motor_speed_estimators.png").is_file()
    # progress: one line per experiment with its command, one with its result
    assert any(m.startswith("[2/3] 5.3") for m in messages) and any("-> completed" in m for m in messages)
    by = {r.experiment.key: r for r in res.results}
    printed, tuned = by["5.2-robust"].analysis.scalars, by["sens-tuned-esc"].analysis.scalars
    # Fig. 13: with the printed lambda_omega2 = 5 the estimate ramps (5 rad/s^3 * 4 s), delta is ~380
    assert printed["esc_xi2_end_omega"] == pytest.approx(20.0, abs=0.5)
    assert printed["esc_delta_mean_omega"] > 300.0
    assert tuned["esc_err_rms_omega"] < 0.1 * printed["esc_err_rms_omega"]
    assert "Figure 13\n\n" in doc and "differs (see Differences)" in doc
    assert "### Fig. 13: the speed-loop estimators do not track" in doc
    for row in ("5.2-robust", "5.3", "sens-tuned-esc"):
        assert f"| `{row}` |" in doc


def test_unknown_experiment_is_bad_input(capsys):
    assert main(["replicate", "--only", "5.2-robust,nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_an_experiment_that_cannot_fly_costs_its_row_not_the_document(tmp_path, monkeypatch):
    def broken(exp, out, **_):
        raise RuntimeError(f"no autopilot for {exp.key}")

    monkeypatch.setattr(rp, "_fly", broken)
    res = rp.run_replication(tmp_path, quick=True, only=("5.3",), progress=False, say=lambda _: None)
    assert res.exit_code == 1
    doc = res.document.read_text(encoding="utf-8")
    assert "| `5.3` | failed |" in doc and "### Figure 15" in doc
    assert "not drawn" in doc  # Fig. 15 says it could not be drawn instead of pointing at nothing


def test_the_papers_law_with_the_ground_hold_takes_off_without_hopping(tmp_path):
    """Sensitivity row sens-paper-law, its first 3.5 s: it used to hop six times in 0.1 s and crash at 2.6 s.

    The ground hold levelled the tilt references while landed, and with no governor (the paper's law)
    each lift-off stepped them back to the demand (controllers/outer_loop.py, "Ground hold").
    """
    from bridge.logging import read_log
    from bridge.runner import run_inprocess

    sc = load_scenario(str(rp.REPO / "scenarios/paper_simulink_paper_law.yaml"), ["duration_s=3.5"])
    assert sc.controller.outer.ground_hold and sc.controller.outer.large_signal.governor_rate_rad_s == 0.0
    res = run_inprocess(sc, tmp_path, progress=False, write_report=False)
    assert res.summary["status"] == "completed" and res.summary["peak_tilt_deg"] < 10.0
    landed = read_log(tmp_path / "log.f64")["landed"] > 0.5
    lift_offs = int(np.count_nonzero(landed[:-1] & ~landed[1:]))
    assert lift_offs <= 2, lift_offs  # measured: 1 (before the fix: 6 within 0.1 s)
