"""Scenario files: every shipped one loads; every mistake is named by file and key path."""

from __future__ import annotations

import dataclasses
import math
import re
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest
import yaml

import bridge.scenario as scenario_module
from bridge.scenario import (METRIC_NAMES, ControllerConfig, Expectation, Scenario, ScenarioError, build,
                             load_scenario, scenario_to_dict)
from sim.params import ParamError

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("*.yaml"))


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text), encoding="utf-8")
    return p


def error_of(path: Path, overrides: tuple[str, ...] = ()) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, overrides)
    return info.value


def minimal(body: str = "") -> str:
    return "name: t\nduration_s: 1.0\n" + textwrap.dedent(body)


# --------------------------------------------------------------------------- the shipped files

def test_the_shipped_scenarios_are_there() -> None:
    names = {p.stem for p in SCENARIOS}
    assert {"paper_simulink", "hover", "step_no_wind", "waypoints_square", "strong_wind", "paper_px4",
            "ci_smoke"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.name)
def test_every_shipped_scenario_loads(path: Path) -> None:
    s = load_scenario(path)
    assert s.name == path.stem
    assert s.duration_s > 0
    assert s.source_path == str(path)
    assert any(e.metric == "crashed" and e.equals is False for e in s.expect)


def test_paper_simulink_is_section_5_2() -> None:
    s = load_scenario(ROOT / "scenarios" / "paper_simulink.yaml")
    a, m = s.vehicle.airframe, s.vehicle.motor
    assert (a.mass_kg, a.arm_length_m, a.Ixx_kg_m2, a.Iyy_kg_m2, a.Izz_kg_m2) == (1.3, 0.175, 0.081, 0.081, 0.142)
    assert (m.K_b_V_s_rad, m.K_m_N_m_A, m.R_ohm, m.B_m_N_m_s_rad, m.J_m_kg_m2, m.L_H) == (
        0.01038, 0.04, 0.2, 0.0002, 4.9e-6, 0.7e-3)
    v = s.variations
    assert (v.m, v.Ixx, v.Iyy, v.Izz, v.K_m, v.B_m, v.J_m, v.L) == (1.05,) * 7 + (1.10,)
    assert (v.K_b, v.R, v.C_tau, v.C_D) == (1.0,) * 4
    assert s.plant.airframe.mass_kg == pytest.approx(1.365)  # the controller keeps 1.3
    w = s.wind
    assert w.model == "paper_gust" and w.speed_kmh == 20.0 and w.omega_w_rad_s == 0.1
    assert w.direction_rad == pytest.approx(7 * math.pi / 4, abs=1e-15)
    assert s.reference.type == "step" and s.reference.target_m == (1.0, 1.0, 1.0) and s.reference.yaw_rad == 0
    assert s.initial.position_m == (0.0, 0.0, 0.0) and s.initial.rotor_speed_rad_s == 0.0
    assert (s.rates.controller_hz, s.rates.esc_hz, s.duration_s) == (1000.0, 8000.0, 20.0)
    assert (s.esc.mode, s.esc.law, s.controller.name) == ("speed_loop", "robust", "robust")
    assert (s.motor_loop.k_omega, s.motor_loop.k_i, s.motor_loop.k0_i) == (30.0, 1000.0, 10.0)
    g = s.controller.outer  # the paper's printed gains
    assert (g.x.k1, g.y.k1, g.z.k1, g.x.k2, g.y.k2, g.z.k2) == (2, 2, 2, 5, 5, 11)
    assert (g.phi.k1, g.phi.k01, g.phi.k2, g.phi.k02) == (35, 25, 60, 25) == (
        g.theta.k1, g.theta.k01, g.theta.k2, g.theta.k02)
    assert (g.psi.k1, g.psi.k2, g.psi.k02) == (5, 5, 0.5)
    e = g.estimators
    assert [(c.lambda1, c.lambda2) for c in (e.x, e.y, e.z, e.phi, e.theta, e.psi)] == [
        (9, 2), (9, 2), (15, 2), (10, 1), (10, 1), (5, 1)]
    # within ~3x of what the robust controller achieves (0.05 mm), so that a regression fails
    assert {x.metric: x for x in s.expect}["final_position_error_m"].max == 0.00015


def test_ci_smoke_extends_the_paper_run_shorter_and_looser() -> None:
    paper = load_scenario(ROOT / "scenarios" / "paper_simulink.yaml")
    smoke = load_scenario(ROOT / "scenarios" / "ci_smoke.yaml")
    assert smoke.duration_s <= 5.0
    assert (smoke.variations, smoke.wind, smoke.controller, smoke.motor_loop) == (
        paper.variations, paper.wind, paper.controller, paper.motor_loop)
    limit = {e.metric: e.max for e in smoke.expect}["final_position_error_m"]
    assert limit > {e.metric: e.max for e in paper.expect}["final_position_error_m"]


def test_paper_px4_is_section_5_2_flown_by_the_robust_controller_through_px4() -> None:
    s = load_scenario(ROOT / "scenarios" / "paper_px4.yaml")
    paper = load_scenario(ROOT / "scenarios" / "paper_simulink.yaml")
    assert (s.controller.name, s.esc.mode, s.esc.law) == ("robust", "speed_loop", "robust")
    assert s.controller.state_source == "ekf2_vision" and not s.controller.wind_measured
    # Section 5.3: "identical flight references, initial conditions, UAV
    # parameters, parametric variations and external disturbances".
    assert (s.reference, s.initial, s.vehicle, s.variations, s.wind) == (
        paper.reference, paper.initial, paper.vehicle, paper.variations, paper.wind)
    # the printed 5.3 attitude gain; the position gains stay 5.2's (scenario file: why)
    assert s.controller.outer.phi.k1 == s.controller.outer.theta.k1 == 30.6
    assert s.controller.outer.x == paper.controller.outer.x and s.controller.outer.z == paper.controller.outer.z


def test_the_px4_pid_comparison_keeps_the_5_3_conditions_on_open_loop_escs() -> None:
    s = load_scenario(ROOT / "scenarios" / "paper_px4_pid.yaml")
    px4 = load_scenario(ROOT / "scenarios" / "paper_px4.yaml")
    assert (s.controller.name, s.esc.mode, s.rates.controller_period_us) == ("px4_pid", "open_loop", 4000)
    assert (s.reference, s.initial, s.vehicle, s.variations, s.wind) == (
        px4.reference, px4.initial, px4.vehicle, px4.variations, px4.wind)


def test_strong_wind_is_harder_than_the_paper() -> None:
    s = load_scenario(ROOT / "scenarios" / "strong_wind.yaml")
    assert s.wind.model == "dryden" and 30 <= s.wind.speed_kmh <= 40
    factors = [getattr(s.variations, n) for n in s.variations.names()]
    assert max(abs(f - 1.0) for f in factors) == pytest.approx(0.2)


# --------------------------------------------------------------------------- one test per kind of error

def test_unknown_key_suggests_the_closest(tmp_path: Path) -> None:
    p = write(tmp_path, "typo.yaml", minimal("vehicle:\n  airframe:\n    mass: 1.3\n"))
    e = error_of(p)
    assert e.key_path == "vehicle.airframe.mass"
    assert str(e).startswith(f"{p}: vehicle.airframe.mass: ")
    assert "did you mean 'mass_kg'?" in str(e)
    assert "line 5" in str(e)


def test_a_wrong_type_is_an_error(tmp_path: Path) -> None:
    p = write(tmp_path, "type.yaml", minimal("wind:\n  speed_kmh: fast\n"))
    e = error_of(p)
    assert str(e) == f"{p}: wind.speed_kmh: expected a number, found 'fast' (line 4)"


def test_yaml_1_1_exponents_get_a_hint(tmp_path: Path) -> None:
    e = error_of(write(tmp_path, "exp.yaml", minimal("vehicle:\n  motor:\n    L_H: 7e-4\n")))
    assert e.key_path == "vehicle.motor.L_H" and "1.0e-6" in str(e)


def test_int_fields_reject_bools_and_floats(tmp_path: Path) -> None:
    assert error_of(write(tmp_path, "a.yaml", minimal("seed: true\n"))).key_path == "seed"
    e = error_of(write(tmp_path, "b.yaml", minimal("seed: 1.5\n")))
    assert "seed: expected an integer, found 1.5" in str(e)


def test_a_missing_required_key_is_named(tmp_path: Path) -> None:
    p = write(tmp_path, "missing.yaml", "name: t\n")
    e = error_of(p)
    assert e.key_path == "duration_s"
    assert str(e).startswith(f"{p}: duration_s: expected a number (required), found nothing")


def test_an_out_of_range_value_is_named_by_its_key_path(tmp_path: Path) -> None:
    p = write(tmp_path, "range.yaml", minimal("vehicle:\n  airframe:\n    mass_kg: -1.3\n"))
    e = error_of(p)
    assert str(e) == f"{p}: vehicle.airframe.mass_kg: expected a finite number > 0, found -1.3 (line 5)"


def test_a_rate_that_is_not_an_integer_multiple_is_rejected(tmp_path: Path) -> None:
    # 1600 Hz is 625 us: a multiple of the 125 us ESC period but not of the 1000 us physics period.
    p = write(tmp_path, "rate.yaml", minimal("rates: {esc_hz: 8000, physics_hz: 1000, controller_hz: 1600}\n"))
    e = error_of(p)
    assert e.key_path == "rates.controller_hz" and str(p) in str(e) and "physics period" in str(e)


def test_a_sensor_rate_must_be_a_multiple_of_the_physics_period(tmp_path: Path) -> None:
    p = write(tmp_path, "sensor.yaml", minimal("sensors:\n  baro:\n    rate_hz: 400\n"))  # 2500 us
    e = error_of(p)
    assert e.key_path == "sensors.baro.rate_hz" and str(p) in str(e)
    assert "multiple of the physics period (1000 us" in str(e)


def test_a_bad_literal_lists_the_choices(tmp_path: Path) -> None:
    p = write(tmp_path, "lit.yaml", minimal("controller:\n  name: robsut\n"))
    e = error_of(p)
    assert str(e) == (f"{p}: controller.name: expected one of 'robust', 'nominal', 'px4_pid', "
                      f"found 'robsut' (line 4)")


def test_an_unknown_expectation_metric_is_rejected(tmp_path: Path) -> None:
    p = write(tmp_path, "metric.yaml", minimal("expect:\n  final_position_error: {max: 0.01}\n"))
    e = error_of(p)
    assert e.key_path == "expect.final_position_error" and str(p) in str(e)
    assert "did you mean 'final_position_error_m'?" in str(e)


def test_a_yes_no_metric_needs_a_boolean(tmp_path: Path) -> None:
    e = error_of(write(tmp_path, "bool.yaml", minimal("expect:\n  crashed: {max: 1}\n")))
    assert e.key_path == "expect.crashed.equals"


def test_non_hurwitz_gains_are_rejected_at_their_key_path(tmp_path: Path) -> None:
    p = write(tmp_path, "hurwitz.yaml", minimal("controller:\n  outer:\n    z: {k2: 11.0, k02: -0.5}\n"))
    e = error_of(p)
    assert e.key_path == "controller.outer.z.k02" and str(p) in str(e) and "Hurwitz" in str(e)


def test_controller_and_esc_mode_must_match(tmp_path: Path) -> None:
    p = write(tmp_path, "pair.yaml", minimal("controller: {name: px4_pid}\n"))  # default ESC: speed_loop
    e = error_of(p)
    assert e.key_path == "esc.mode" and "'open_loop' for controller.name 'px4_pid'" in str(e)
    ok = load_scenario(p, ["esc.mode=open_loop"])
    assert (ok.controller.name, ok.esc.mode) == ("px4_pid", "open_loop")


def test_duration_must_be_positive(tmp_path: Path) -> None:
    e = error_of(write(tmp_path, "dur.yaml", "name: t\nduration_s: -3\n"))
    assert e.key_path == "duration_s" and "found -3.0" in str(e)


def test_a_yaml_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    p = write(tmp_path, "syntax.yaml", "name: t\nduration_s: 1.0\nwind: {model: none\nseed: 1\n")
    e = error_of(p)
    assert str(p) in str(e) and "valid YAML" in str(e)
    assert re.search(r"line [45]", str(e))


def test_a_top_level_that_is_not_a_mapping_is_an_error(tmp_path: Path) -> None:
    e = error_of(write(tmp_path, "list.yaml", "- name: t\n"))
    assert "a mapping of scenario keys at the top level" in str(e) and "line 1" in str(e)
    assert "empty.yaml" in str(error_of(write(tmp_path, "empty.yaml", "")))


def test_duplicate_keys_are_an_error(tmp_path: Path) -> None:
    e = error_of(write(tmp_path, "dup.yaml", minimal("seed: 1\nseed: 2\n")))
    assert e.key_path == "seed" and "line 4" in str(e)


def test_an_extends_cycle_is_detected(tmp_path: Path) -> None:
    write(tmp_path, "a.yaml", "extends: b.yaml\nname: a\nduration_s: 1.0\n")
    write(tmp_path, "b.yaml", "extends: a.yaml\nname: b\n")
    e = error_of(tmp_path / "a.yaml")
    assert e.key_path == "extends" and "cycle" in str(e) and "a.yaml" in str(e) and "b.yaml" in str(e)


def test_extending_a_missing_file_is_an_error(tmp_path: Path) -> None:
    e = error_of(write(tmp_path, "orphan.yaml", "extends: nowhere.yaml\nname: t\nduration_s: 1\n"))
    assert e.key_path == "extends" and "nowhere.yaml" in str(e)


def test_a_bad_override_names_its_key(tmp_path: Path) -> None:
    p = write(tmp_path, "ok.yaml", minimal())
    e = error_of(p, ("wind.speeed_kmh=30",))
    assert e.key_path == "wind.speeed_kmh" and str(p) in str(e)
    assert "did you mean 'speed_kmh'?" in str(e) and "--set wind.speeed_kmh=30" in str(e)
    assert error_of(p, ("wind.speed_kmh=-3",)).key_path == "wind.speed_kmh"
    assert "key.path=value" in str(error_of(p, ("seed",)))
    assert error_of(p, ("name.sub=1",)).key_path == "name"  # cannot set a key inside a string


def test_every_error_of_a_file_is_reported(tmp_path: Path) -> None:
    p = write(tmp_path, "many.yaml", minimal("""\
        vehicle:
          airframe: {mass: 1.3, Ixx_kg_m2: -1}
        wind: {model: gale}
        controller: {name: robsut}
        """))
    e = error_of(p)
    paths = [x.key_path for x in e.errors]
    assert paths == ["vehicle.airframe.mass", "vehicle.airframe.Ixx_kg_m2", "wind.model", "controller.name"]
    lines = str(e).splitlines()
    assert len(lines) == 4 and all(line.startswith(f"{p}: ") for line in lines)


# --------------------------------------------------------------------------- extends and overrides

def test_extends_merges_recursively_and_lists_replace(tmp_path: Path) -> None:
    write(tmp_path, "parent.yaml", minimal("""\
        vehicle: {airframe: {mass_kg: 2.0, Ixx_kg_m2: 0.1}}
        initial: {position_m: [1.0, 2.0, 0.0]}
        expect: {final_position_error_m: {max: 0.01}, crashed: {equals: false}}
        """))
    (tmp_path / "sub").mkdir()
    c = write(tmp_path, "sub/child.yaml", """\
        extends: ../parent.yaml
        name: child
        vehicle: {airframe: {mass_kg: 3.0}}
        initial: {position_m: [0.0, 0.0, 0.5]}
        expect: {final_position_error_m: {max: 0.05}, crashed: null}
        """)
    s = load_scenario(c)
    assert s.name == "child" and s.duration_s == 1.0
    assert (s.vehicle.airframe.mass_kg, s.vehicle.airframe.Ixx_kg_m2) == (3.0, 0.1)
    assert s.initial.position_m == (0.0, 0.0, 0.5)
    assert [(x.metric, x.max) for x in s.expect] == [("final_position_error_m", 0.05)]


def test_an_error_in_a_parent_says_where_the_value_was_written(tmp_path: Path) -> None:
    write(tmp_path, "parent.yaml", minimal("wind: {model: gale}\n"))
    c = write(tmp_path, "child.yaml", "extends: parent.yaml\nname: c\n")
    e = error_of(c)
    assert str(e).startswith(f"{c}: wind.model: ") and f"line 3 of {tmp_path / 'parent.yaml'}" in str(e)


def test_overrides_are_applied_after_extends_and_validated(tmp_path: Path) -> None:
    p = write(tmp_path, "base.yaml", minimal("wind: {model: paper_gust, speed_kmh: 20}\n"))
    s = load_scenario(p, ["wind.speed_kmh=30", "controller.name=nominal", "seed=7",
                          "initial.position_m=[0, 0, 2]", "reference.target_m=[1, 2, 3]"])
    assert (s.wind.speed_kmh, s.wind.model, s.controller.name, s.seed) == (30.0, "paper_gust", "nominal", 7)
    assert s.initial.position_m == (0.0, 0.0, 2.0) and s.reference.target_m == (1.0, 2.0, 3.0)
    shipped = load_scenario(ROOT / "scenarios" / "ci_smoke.yaml", ["duration_s=1.0"])
    assert shipped.duration_s == 1.0 and shipped.wind.model == "paper_gust"


def test_an_override_can_add_a_section_the_file_does_not_have(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, "bare.yaml", minimal()), ["vehicle.battery.voltage_V=14.8"])
    assert s.vehicle.battery.voltage_V == 14.8


# --------------------------------------------------------------------------- safety and round trip

def test_loading_uses_the_safe_loader_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = write(tmp_path, "evil.yaml", minimal("description: !!python/object/apply:os.system ['echo pwned']\n"))
    e = error_of(p)
    assert "valid YAML" in str(e) and str(p) in str(e)
    loaders: list[type] = []
    real_load = yaml.load

    def spy(stream, Loader):  # noqa: N803 (PyYAML's name)
        loaders.append(Loader)
        return real_load(stream, Loader)

    monkeypatch.setattr(yaml, "load", spy)
    monkeypatch.setattr(yaml, "unsafe_load", lambda *a, **k: pytest.fail("unsafe_load used"))
    monkeypatch.setattr(yaml, "full_load", lambda *a, **k: pytest.fail("full_load used"))
    load_scenario(ROOT / "scenarios" / "ci_smoke.yaml", ["seed=3"])
    assert loaders and all(issubclass(L, yaml.SafeLoader) for L in loaders)
    source = Path(scenario_module.__file__).read_text(encoding="utf-8")
    assert "yaml.load(" not in source and "FullLoader" not in source and "UnsafeLoader" not in source


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.name)
def test_a_resolved_scenario_round_trips_through_yaml(path: Path, tmp_path: Path) -> None:
    s = load_scenario(path)
    dumped = write(tmp_path, "resolved.yaml", yaml.safe_dump(scenario_to_dict(s), sort_keys=False))
    assert dataclasses.replace(load_scenario(dumped), source_path=s.source_path) == s


# --------------------------------------------------------------------------- the generic builder

@dataclass(frozen=True)
class _Inner:
    gain: float = 1.0

    def __post_init__(self) -> None:
        if self.gain < 0:
            raise ParamError("gain", "a number >= 0", self.gain)


@dataclass(frozen=True)
class _Outer:
    count: int
    mode: Literal["a", "b"] = "a"
    vec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    many: tuple[float, ...] = ()
    limit: float | None = None
    inner: _Inner = field(default_factory=_Inner)
    table: dict[str, _Inner] = field(default_factory=dict)


def test_build_constructs_by_annotation() -> None:
    out = build(_Outer, {"count": 2, "mode": "b", "vec": [1, 2, 3], "many": [4], "limit": 3,
                         "inner": {"gain": 2}, "table": {"p": {"gain": 0.5}}})
    assert out == _Outer(2, "b", (1.0, 2.0, 3.0), (4.0,), 3.0, _Inner(2.0), {"p": _Inner(0.5)})
    assert isinstance(out.vec[0], float) and isinstance(out.limit, float)
    assert build(_Outer, {"count": 1, "limit": None}).limit is None


@pytest.mark.parametrize("data, path, expected", [
    ({"count": 1.0}, "count", "an integer"),
    ({"count": True}, "count", "an integer"),
    ({"count": 1, "mode": "c"}, "mode", "one of 'a', 'b'"),
    ({"count": 1, "vec": [1, 2]}, "vec", "a list of 3 numbers"),
    ({"count": 1, "many": [1, "x"]}, "many[1]", "a number"),
    ({"count": 1, "limit": "none"}, "limit", "a number or null"),
    ({"count": 1, "inner": {"gain": -1}}, "inner.gain", "a number >= 0"),
    ({"count": 1, "table": {"p": {"gian": 1}}}, "table.p.gian", "did you mean 'gain'?"),
    ({"count": 1, "inner": 3}, "inner", "a mapping of _Inner fields"),
    ({}, "count", "(required)"),
])
def test_build_rejects(data: dict, path: str, expected: str) -> None:
    with pytest.raises(ScenarioError) as info:
        build(_Outer, data, "top", file="f.yaml")
    assert info.value.key_path == f"top.{path}" and info.value.file == "f.yaml"
    assert expected in info.value.expected


def test_expectation_check() -> None:
    e = Expectation("final_position_error_m", max=0.01)
    assert e.check(0.005) and not e.check(0.02) and not e.check(float("nan"))
    assert Expectation("crashed", equals=False).check(False) and not Expectation("crashed", equals=False).check(True)
    assert Expectation("settling_time_s", min=1.0, max=5.0).describe() == "settling_time_s >= 1 and <= 5"
    with pytest.raises(ParamError):
        Expectation("no_such_metric", max=1.0)
    assert len(set(METRIC_NAMES)) == len(METRIC_NAMES)
    assert {"estimator_rms_error_psi", "rms_position_error_raw_m", "settling_lag_s"} <= set(METRIC_NAMES)


def test_controller_config_defaults_follow_the_paper() -> None:
    c = ControllerConfig()
    assert (c.name, c.wind_measured, c.state_source) == ("robust", True, "truth")
    assert Scenario(name="x", duration_s=1.0).esc.mode == "speed_loop"


# --------------------------------------------------------------------------- limits (issue 8)
# A file that is not text, or a number that cannot be meant, is a ScenarioError naming the file and
# key path (the CLI's exit 2), never a traceback and never a run that does not end.

def _cli_validate(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from bridge.cli import main

    code = main(["validate", str(path)])
    return code, capsys.readouterr().err


def test_a_file_that_is_not_utf8_is_exit_2_naming_the_file_and_line(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "latin1.yaml"
    p.write_bytes(b"name: t\nduration_s: 1.0\ndescription: caf\xe9\n")  # Latin-1, not UTF-8
    e = error_of(p)
    assert e.file == str(p) and "UTF-8" in e.expected and "0xe9" in str(e) and "line 3" in str(e)
    code, err = _cli_validate(p, capsys)
    assert code == 2 and str(p) in err and "Traceback" not in err


def test_a_binary_file_is_exit_2_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import random

    p = tmp_path / "binary.yaml"
    rng = random.Random(3)
    p.write_bytes(bytes(rng.randrange(256) for _ in range(4096)))
    e = error_of(p)
    assert e.file == str(p) and ("text" in e.expected or "UTF-8" in e.expected)
    code, err = _cli_validate(p, capsys)
    assert code == 2 and str(p) in err


def test_an_oversized_file_an_alias_bomb_and_deep_nesting_are_errors(tmp_path: Path) -> None:
    big = tmp_path / "big.yaml"
    big.write_text(minimal() + "#" * scenario_module.MAX_FILE_BYTES + "\n", encoding="utf-8")
    assert "at most" in error_of(big).expected
    bomb = "a: &a [x, x, x, x, x, x, x, x, x, x]\n"
    for i in range(1, 9):  # 10**9 leaves once expanded
        bomb += f"{chr(97 + i)}: &{chr(97 + i)} [" + ", ".join([f"*{chr(96 + i)}"] * 10) + "]\n"
    e = error_of(write(tmp_path, "bomb.yaml", minimal(bomb)))
    assert "YAML nodes" in str(e.found)
    e = error_of(write(tmp_path, "deep.yaml", minimal("d: " + "[" * 5000 + "]" * 5000 + "\n")))
    assert "nest" in e.expected


def test_a_duration_beyond_the_bound_is_rejected_and_the_bound_itself_loads(tmp_path: Path) -> None:
    e = error_of(write(tmp_path, "long.yaml", "name: t\nduration_s: 1.0e+12\n"))
    assert e.key_path == "duration_s" and len(e.errors) == 1
    assert f"at most {scenario_module.MAX_DURATION_S:g} s" in e.expected and "1000000000000.0" in str(e)
    ok = write(tmp_path, "hour.yaml", f"name: t\nduration_s: {scenario_module.MAX_DURATION_S}\n")
    assert load_scenario(ok).duration_s == scenario_module.MAX_DURATION_S


@pytest.mark.parametrize("body, key", [
    ("reference: {yaw_rad: .inf}\n", "reference.yaw_rad"),
    ("initial: {euler_rad: [0.0, .nan, 0.0]}\n", "initial.euler_rad[1]"),
    ("controller: {px4: {mpc_xy_p: 1.0e+300}}\n", "controller.px4.mpc_xy_p"),
])
def test_every_number_is_finite_and_of_sane_magnitude(tmp_path: Path, body: str, key: str) -> None:
    e = error_of(write(tmp_path, "num.yaml", minimal(body)))
    assert key in {x.key_path for x in e.errors}, str(e)
    assert str(tmp_path) in str(e)


@pytest.mark.parametrize("body, key, expected", [
    ("rates: {esc_hz: 500000.0, physics_hz: 1000.0}\n", "rates.esc_hz", "at most 100000 Hz"),
    ("wind: {model: constant, speed_kmh: 1.0e+4}\n", "wind.speed_kmh", "at most 300 km/h"),
    ("initial: {position_m: [0.0, 0.0, 1.0e+7]}\n", "initial.position_m[2]", "at most 10000 m"),
    ("initial: {velocity_m_s: [500.0, 0.0, 0.0]}\n", "initial.velocity_m_s[0]", "at most 100 m/s"),
    ("initial: {body_rates_rad_s: [0.0, 0.0, 1000.0]}\n", "initial.body_rates_rad_s[2]", "at most 100 rad/s"),
    ("reference: {type: waypoints, waypoints: [[0.0, 0.0, 0.0, 20000.0, 0.0]]}\n", "reference.waypoints[0][3]",
     "at most 10000 m"),
])
def test_rates_and_magnitudes_have_upper_bounds_named_by_key_path(tmp_path: Path, body: str, key: str,
                                                                   expected: str) -> None:
    p = write(tmp_path, "big.yaml", minimal(body))
    e = error_of(p)
    hit = [x for x in e.errors if x.key_path == key]
    assert hit and expected in hit[0].expected and str(p) in str(e), str(e)
    assert "line 3" in str(hit[0])  # where the value was written


def test_physics_slower_than_the_controller_is_rejected_with_that_reason(tmp_path: Path) -> None:
    p = write(tmp_path, "slow.yaml", minimal("rates: {physics_hz: 250.0, controller_hz: 1000.0}\n"))
    e = error_of(p)
    assert e.key_path == "rates.controller_hz" and "physics_hz >= controller_hz" in e.expected
    assert e.found == 1000.0 and "line 3" in str(e)
    s = load_scenario(write(tmp_path, "equal.yaml", minimal("rates: {physics_hz: 1000.0, controller_hz: 1000.0}\n")))
    assert s.rates.physics_period_us == s.rates.controller_period_us
    e = error_of(write(tmp_path, "slow2.yaml", minimal()), ("rates.physics_hz=500.0",))  # default controller 1 kHz
    assert e.key_path == "rates.controller_hz" and "--set rates.physics_hz=500.0" not in e.note
