"""Scenario files: YAML -> one frozen ``Scenario`` dataclass, validated once at load.

How it works:

1. ``load_scenario(path, overrides)`` reads the file with ``yaml.safe_load``
   (never ``yaml.load``; ``yaml.compose`` with the safe loader only to learn line
   numbers and reject duplicate keys). ``extends: other.yaml`` (relative to the
   file) is loaded first and the child merged over it recursively: mappings
   merge, every other value (lists included) replaces. Cycles are an error.
2. Overrides ``"key.path=value"`` (the CLI's ``--set``) are applied to the merged
   mapping; ``value`` is parsed with ``yaml.safe_load`` (so ``30``, ``nominal``,
   ``[1, 1, 1]``, ``true`` mean what they do in a file).
3. ``build(Scenario, data)`` constructs the dataclass tree generically from the
   type annotations (``typing.get_type_hints``): float (int accepted), int (bool
   and float rejected), bool, str, ``Literal[...]``, ``tuple[float, ...]`` and
   fixed-length tuples (from lists), nested dataclasses, ``X | None``,
   ``dict[str, X]``. Missing keys take the dataclass default; unknown keys are
   errors with the closest known key suggested; a ``sim.params.ParamError`` from
   a ``__post_init__`` becomes an error at ``key.path.<field>``.
4. Cross-field checks (``Scenario.__post_init__``): duration > 0, sensor
   periods multiples of the physics period, outer-loop gains Hurwitz
   (``controllers.gains.check_hurwitz``), controller/ESC pairing.
5. Limits, so that a typo cannot start a run that never ends or a model that
   means nothing: every number finite and within ``MAX_MAGNITUDE``; the
   duration at most ``MAX_DURATION_S``; ``rates.esc_hz`` (the base tick, the
   fastest rate) at most ``MAX_ESC_HZ`` and ``physics_hz >= controller_hz``;
   wind, initial state and reference within ``MAX_WIND_KMH``,
   ``MAX_DISTANCE_M``, ``MAX_SPEED_M_S``, ``MAX_RATE_RAD_S``. The file itself
   is UTF-8 text of at most ``MAX_FILE_BYTES`` and ``MAX_YAML_NODES`` nodes
   (anchors counted as expanded), so a binary file, a wrong encoding or an
   alias bomb is an error naming the file, not a traceback.

Every problem is a ``ScenarioError(file, key_path, found, expected)``; all the
problems of one file are collected and raised together (``err.errors``), the
first one first, e.g.::

    scenarios/x.yaml: wind.V_w0_km_h: expected a finite number >= 0, found -3 (line 12)
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import os
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from bridge.faults import FaultsConfig
from controllers.gains import OuterLoopGains, check_hurwitz
from controllers.motor_loop import MotorLoopGains
from controllers.px4_pid import Px4Gains
from controllers.reference import ReferenceConfig
from sim.config import EscConfig, GroundConfig, InitialState, RatesConfig, SimConfig, period_us
from sim.params import ParameterFactors, ParamError, VehicleParams
from sim.sensors import SensorConfig
from sim.wind import AeroParams, WindConfig

T = TypeVar("T")

__all__ = [
    "METRIC_NAMES", "BOOL_METRICS", "ScenarioError", "ControllerConfig", "Expectation",
    "Scenario", "build", "load_scenario", "scenario_to_dict",
    "MAX_DURATION_S", "MAX_ESC_HZ", "MAX_MAGNITUDE", "MAX_DISTANCE_M", "MAX_SPEED_M_S", "MAX_RATE_RAD_S",
    "MAX_WIND_KMH", "MAX_FILE_BYTES", "MAX_YAML_NODES",
]

# Limits (section 5 of the module text). Generous for any quadrotor run, small enough that a wrong
# exponent is caught at load instead of running for days or overflowing the model.
MAX_DURATION_S = 3600.0  # one hour of vehicle time (~4 GB of log at 1 kHz)
MAX_ESC_HZ = 100_000.0  # the base tick; physics and controller periods are multiples of it
MAX_MAGNITUDE = 1e9  # any number in a scenario (gains reach 1e5)
MAX_DISTANCE_M = 10_000.0  # initial position and reference positions
MAX_SPEED_M_S = 100.0  # initial velocity
MAX_RATE_RAD_S = 100.0  # initial body rates
MAX_WIND_KMH = 300.0  # wind.speed_kmh (a strong hurricane)
MAX_FILE_BYTES = 1 << 20  # a scenario file (the largest in scenarios/ is ~3 KB)
MAX_YAML_NODES = 100_000  # YAML nodes in one file, aliases expanded


# --------------------------------------------------------------------------- errors

class _Missing:
    """Marker for 'no value given' in error messages."""

    def __repr__(self) -> str:
        return "nothing"


NOTHING: Any = _Missing()


def _show(value: object) -> str:
    """A found value as the user wrote it (YAML spelling for null/bools)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return repr(value if len(value) <= 80 else value[:77] + "...")  # a whole file is not a message
    if isinstance(value, Mapping):
        return "a mapping" if value else "an empty mapping"
    if isinstance(value, float):
        return repr(value)
    return str(value) if isinstance(value, (int, _Missing)) else repr(value)


class ScenarioError(ValueError):
    """A scenario that cannot be loaded: file, key path, what was found, what was expected.

    ``errors`` holds every problem found in the file (this one first); ``str``
    shows all of them, one per line. ``note`` says where the value came from
    (line, parent file, ``--set``).
    """

    def __init__(self, file: str, key_path: str, found: object, expected: str, note: str = "",
                 errors: Sequence["ScenarioError"] = ()) -> None:
        self.file, self.key_path, self.found, self.expected, self.note = file, key_path, found, expected, note
        self.errors: tuple[ScenarioError, ...] = tuple(errors) or (self,)
        super().__init__(self._line())

    def _line(self) -> str:
        note = f" ({self.note})" if self.note else ""
        return f"{self.file}: {self.key_path or '(top level)'}: expected {self.expected}, found {_show(self.found)}{note}"

    def __str__(self) -> str:
        return "\n".join(e._line() for e in self.errors)


class _CrossFieldErrors(ParamError):
    """Several ParamErrors from one ``__post_init__`` (the scenario's cross-field checks)."""

    def __init__(self, problems: Sequence[ParamError]) -> None:
        self.problems = tuple(problems)
        first = self.problems[0]
        super().__init__(first.field_name, first.expected, first.found)
        self.args = ("; ".join(str(p) for p in self.problems),)


# --------------------------------------------------------------------------- generic builder

_BAD: Any = object()  # a value that could not be built (its error is already recorded)


@dataclass
class _Ctx:
    """Where errors go while building: the file name and the origin of each key path."""

    file: str
    errors: list[ScenarioError] = field(default_factory=list)
    origin: Callable[[str], str] = lambda path: ""

    def error(self, path: str, found: object, expected: str) -> object:
        self.errors.append(ScenarioError(self.file, path, found, expected, self.origin(path)))
        return _BAD


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


@lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except NameError as e:  # an annotation naming something the module does not import at runtime
        raise TypeError(f"cannot resolve the annotations of {cls.__qualname__}: {e}") from None


def _yaml_fields(cls: type) -> dict[str, dataclasses.Field]:
    """The fields a YAML mapping may set (init fields not marked ``metadata={'yaml': False}``)."""
    return {f.name: f for f in dataclasses.fields(cls) if f.init and f.metadata.get("yaml", True)}


def _describe(tp: Any) -> str:
    """What a value of annotation ``tp`` looks like, for 'expected ...'."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if tp is type(None):
        return "null"
    if origin is Literal:
        return "one of " + ", ".join(_show(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        parts = [_describe(a) for a in args if a is not type(None)]
        return " or ".join(parts) + (" or null" if type(None) in args else "")
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        if args and all(a == args[0] for a in args):
            return f"a list of {len(args)} {_plural(args[0])}"
        return f"a list of {len(args)} items"
    if origin in (list, Sequence):
        return f"a list of {_plural(args[0]) if args else 'items'}"
    if origin in (dict, Mapping):
        return f"a mapping of names to {_plural(args[1]) if len(args) == 2 else 'values'}"
    if dataclasses.is_dataclass(tp):
        return f"a mapping of {tp.__name__} fields"
    return getattr(tp, "__name__", str(tp))


def _plural(tp: Any) -> str:
    basic = {float: "numbers", int: "integers", bool: "booleans", str: "strings"}
    if tp in basic:
        return basic[tp]
    desc = _describe(tp)
    for one, many in (("a list", "lists"), ("a mapping", "mappings")):
        if desc.startswith(one):
            return many + desc[len(one):]
    return desc.removeprefix("a ").removeprefix("an ") + "s"


def _number_hint(value: Any) -> str:
    """PyYAML follows YAML 1.1: 1e5 and 1.0e5 are strings (the exponent needs a dot and a sign)."""
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return ""
        return " (YAML 1.1 reads this as text: write exponents as 1.0e+5 or 1.0e-6)"
    return ""


def _build(tp: Any, value: Any, path: str, ctx: _Ctx) -> Any:
    """Construct a value of annotation ``tp`` from YAML data, recording errors in ``ctx``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return ctx.error(path, value, "a number" + _number_hint(value))
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            return ctx.error(path, value, "an integer")
        return value
    if tp is bool:
        return value if isinstance(value, bool) else ctx.error(path, value, "true or false")
    if tp is str:
        return value if isinstance(value, str) else ctx.error(path, value, "a string")
    if tp is type(None):
        return None if value is None else ctx.error(path, value, "null")
    if tp is Any or tp is object:
        return value
    if origin is Literal:
        # type() too: Literal[1] must not accept true (True == 1 in Python)
        if any(type(value) is type(a) and value == a for a in args):
            return value
        return ctx.error(path, value, _describe(tp))
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None if type(None) in args else ctx.error(path, value, _describe(tp))
        members = [a for a in args if a is not type(None)]
        if len(members) == 1:
            if dataclasses.is_dataclass(members[0]) or typing.get_origin(members[0]) is not None:
                return _build(members[0], value, path, ctx)  # its own, more precise errors
            trial = _Ctx(ctx.file, origin=ctx.origin)
            out = _build(members[0], value, path, trial)
            return out if not trial.errors else ctx.error(path, value, _describe(tp))
        for member in members:  # the first member that builds without an error wins
            trial = _Ctx(ctx.file, origin=ctx.origin)
            out = _build(member, value, path, trial)
            if not trial.errors:
                return out
        return ctx.error(path, value, _describe(tp))
    if origin is tuple or origin in (list, Sequence):
        if not isinstance(value, (list, tuple)):
            return ctx.error(path, value, _describe(tp))
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                return ctx.error(path, list(value), _describe(tp))
            item_types = args
        else:
            item_types = (args[0] if args else Any,) * len(value)
        items = [_build(t, v, f"{path}[{i}]", ctx) for i, (t, v) in enumerate(zip(item_types, value))]
        if any(v is _BAD for v in items):
            return _BAD
        return tuple(items) if origin is tuple else list(items)
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            return ctx.error(path, value, _describe(tp))
        key_t, val_t = args if len(args) == 2 else (str, Any)
        out: dict[Any, Any] = {}
        for k, v in value.items():
            kk = _build(key_t, k, path, ctx)
            vv = _build(val_t, v, _join(path, str(k)), ctx)
            if kk is not _BAD and vv is not _BAD:
                out[kk] = vv
        return out if len(out) == len(value) else _BAD
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _build_dataclass(tp, value, path, ctx)
    raise TypeError(f"the scenario loader cannot build a {tp!r} (at {path or 'top level'})")


# Field-specific parsers, for fields whose YAML form is not their annotation's
# (the expectations mapping). Filled in below the classes.
_FIELD_PARSERS: dict[tuple[type, str], Callable[[Any, str, _Ctx], Any]] = {}


def _closest(key: str, known: list[str]) -> list[str]:
    """The known name a typo most likely meant (also 'mass' -> 'mass_kg': names carry units)."""
    stem = key.split("_")[0]
    return ([k for k in known if stem and k.split("_")[0] == stem][:1]  # same name, other unit
            or difflib.get_close_matches(key, known, n=1, cutoff=0.6)
            or [k for k in known if k.startswith(key.rstrip("_") + "_")][:1]
            or difflib.get_close_matches(key, known, n=1, cutoff=0.5))


def _build_dataclass(cls: type, data: Any, path: str, ctx: _Ctx) -> Any:
    if not isinstance(data, Mapping):
        return ctx.error(path, data, _describe(cls))
    hints, flds = _hints(cls), _yaml_fields(cls)
    unknown = False
    for key in data:
        if not isinstance(key, str) or key not in flds:
            close = _closest(str(key), list(flds))
            hint = f"did you mean {close[0]!r}?" if close else f"known keys: {', '.join(flds)}"
            ctx.error(_join(path, str(key)), key, f"a key of {cls.__name__} ({hint})")
            unknown = True
    bad = False
    kwargs: dict[str, Any] = {}
    for name, f in flds.items():
        sub = _join(path, name)
        if name in data:
            parser = _FIELD_PARSERS.get((cls, name))
            v = parser(data[name], sub, ctx) if parser else _build(hints[name], data[name], sub, ctx)
            if v is _BAD:
                bad = True
            else:
                kwargs[name] = v
        elif f.default is MISSING and f.default_factory is MISSING:
            ctx.error(sub, NOTHING, f"{_describe(hints[name])} (required)")
            bad = True
    if bad:
        return _BAD
    try:
        # Built even after an unknown key, so a range error beside a typo is reported too.
        out = cls(**kwargs)
        return _BAD if unknown else out
    except _CrossFieldErrors as e:
        for p in e.problems:
            ctx.error(_join(path, p.field_name), p.found, p.expected)
    except ParamError as e:
        ctx.error(_join(path, e.field_name), e.found, e.expected)
    except (ValueError, TypeError) as e:  # a __post_init__ that does not use ParamError yet
        ctx.error(path, data, f"valid {cls.__name__} fields ({e})")
    return _BAD


def build(cls: type[T], data: Any, key_path: str = "", *, file: str = "<data>") -> T:
    """Construct frozen dataclass ``cls`` from YAML data; ScenarioError listing every problem."""
    ctx = _Ctx(file)
    out = _build_dataclass(cls, data, key_path, ctx)
    _raise_if(ctx)
    return out


def _raise_if(ctx: _Ctx) -> None:
    if ctx.errors:
        e = ctx.errors[0]
        raise ScenarioError(e.file, e.key_path, e.found, e.expected, e.note, ctx.errors)


# --------------------------------------------------------------------------- the scenario

METRIC_NAMES: tuple[str, ...] = (
    "final_position_error_m", "rms_position_error_m", "max_position_error_after_settling_m",
    "settling_time_s", "overshoot_x_pct", "overshoot_y_pct", "overshoot_z_pct",
    "rms_motor_speed_error_rad_s", "rms_current_error_A", "saturation_fraction",
    "crashed", "completed", "real_time_factor", "peak_tilt_deg", "energy_J",
    "estimator_rms_error_x", "estimator_rms_error_y", "estimator_rms_error_z",
    "estimator_rms_error_phi", "estimator_rms_error_theta", "estimator_rms_error_psi",
    # against the raw target (not the shaped reference) and the vehicle's lag behind the reference
    "final_position_error_raw_m", "rms_position_error_raw_m", "reference_settling_time_s", "settling_lag_s",
)
BOOL_METRICS: tuple[str, ...] = ("crashed", "completed")  # checked with `equals: true|false`


@dataclass(frozen=True)
class Expectation:
    """A pass/fail bound on one run metric: ``min <= value <= max`` and/or ``value == equals``."""

    metric: str
    max: float | None = None
    min: float | None = None
    equals: bool | float | None = None

    def __post_init__(self) -> None:
        if self.metric not in METRIC_NAMES:
            raise ParamError("metric", "a metric name (bridge.scenario.METRIC_NAMES)", self.metric)
        if self.max is None and self.min is None and self.equals is None:
            raise ParamError("max", "at least one of max, min, equals", NOTHING)
        if self.metric in BOOL_METRICS:
            if not isinstance(self.equals, bool) or self.max is not None or self.min is not None:
                raise ParamError("equals", f"only `equals: true|false` for the yes/no metric {self.metric}",
                                 self.equals)
        elif isinstance(self.equals, bool):
            raise ParamError("equals", f"a number for the numeric metric {self.metric}", self.equals)
        if self.max is not None and self.min is not None and self.min > self.max:
            raise ParamError("min", f"a number <= max ({self.max})", self.min)

    def check(self, value: float | bool) -> bool:
        """Whether a measured metric value meets this expectation (NaN never does)."""
        if self.equals is not None:
            if isinstance(self.equals, bool):
                return bool(value) is self.equals
            if not value == self.equals:
                return False
        v = float(value)
        if math.isnan(v):
            return False
        return (self.max is None or v <= self.max) and (self.min is None or v >= self.min)

    def describe(self) -> str:
        """Human form, e.g. ``final_position_error_m <= 0.01``."""
        parts = []
        if self.equals is not None:
            parts.append(f"== {_show(self.equals)}")
        if self.min is not None:
            parts.append(f">= {self.min:g}")
        if self.max is not None:
            parts.append(f"<= {self.max:g}")
        return f"{self.metric} " + " and ".join(parts)


@dataclass(frozen=True)
class ControllerConfig:
    """Which frame controller flies the vehicle, with its gains.

    name: "robust" (Theorem 1), "nominal" (section 3.1, no estimators) or
    "px4_pid" (the PX4-style cascaded PID baseline, normalised open-loop outputs).
    wind_measured: the paper's assumption that the aerodynamic forces and
    torques are measured (pitot tubes) and fed to the control law; False gives
    the controller zeros and leaves the wind to the estimators.
    state_source: what the controller flies on. In process always the
    simulator's truth. Through MAVLink, the autopilot's estimate: "truth"
    (the mock passes the simulator's ODOMETRY on; against PX4 it is taken
    as "ekf2"), "ekf2" (PX4's EKF2 on GPS, baro, mag and IMU; the mock adds
    its EKF2-like estimate error) or "ekf2_vision" (EKF2 also fusing the
    simulator's pose as vision odometry, bridge/px4/airframes).
    """

    name: Literal["robust", "nominal", "px4_pid"] = "robust"
    outer: OuterLoopGains = field(default_factory=OuterLoopGains)
    px4: Px4Gains = field(default_factory=Px4Gains)
    wind_measured: bool = True
    state_source: Literal["truth", "ekf2", "ekf2_vision"] = "truth"
    # Through MAVLink: after the autopilot's failsafe has taken the vehicle in flight (a lost link),
    # the companion takes it back once the autopilot holds and the link is back; otherwise (default)
    # it leaves the vehicle to the failsafe, which lands it.
    reengage_after_link_loss: bool = False


# The ESC mode each frame controller's output is meant for: the paper's
# controllers command rotor speeds (an ESC running the inner loop of section 3.2),
# PX4's mixer writes normalised duty to ordinary ESCs. A mismatch would feed
# speed references as duty (or vice versa), so it is rejected, not allowed.
_ESC_MODE_FOR_CONTROLLER = {"robust": "speed_loop", "nominal": "speed_loop", "px4_pid": "open_loop"}


def _rate_fields(obj: object, prefix: str = "") -> list[tuple[str, float]]:
    """Every ``*_hz`` number in a (nested) config dataclass, with its dotted path."""
    out: list[tuple[str, float]] = []
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out += _rate_fields(v, _join(prefix, f.name))
        elif f.name.endswith("_hz") and isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append((_join(prefix, f.name), float(v)))
    return out


def _numbers(obj: object, path: str) -> typing.Iterator[tuple[str, float]]:
    """Every float in a (nested) config value, with its key path (tuples as ``[i]``)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            if f.init and f.metadata.get("yaml", True):
                yield from _numbers(getattr(obj, f.name), _join(path, f.name))
    elif isinstance(obj, (tuple, list)):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(obj, float):
        yield path, obj


def _limit_problems(sc: "Scenario") -> list[ParamError]:
    """The limits of the module text, section 5."""
    out: list[ParamError] = []
    for path, v in _numbers(sc, ""):
        if not math.isfinite(v):
            out.append(ParamError(path, "a finite number", v))
        elif abs(v) > MAX_MAGNITUDE:
            out.append(ParamError(path, f"a number within +-{MAX_MAGNITUDE:g} (bridge.scenario.MAX_MAGNITUDE)", v))
    if out:
        return out  # the bounds below would only repeat these

    def bound(path: str, values: Sequence[float], limit: float, what: str, unit: str, first: int = 0) -> None:
        for i, v in enumerate(values, first):
            if abs(v) > limit:
                p = f"{path}[{i}]" if len(values) > 1 or first else path
                out.append(ParamError(p, f"{what} of at most {limit:g} {unit}", v))

    if sc.rates.esc_hz > MAX_ESC_HZ:
        out.append(ParamError("rates.esc_hz", f"at most {MAX_ESC_HZ:g} Hz (the base tick; "
                              "bridge.scenario.MAX_ESC_HZ)", sc.rates.esc_hz))
    w = sc.wind
    if w.model != "none":
        bound("wind.speed_kmh", (w.speed_kmh,), MAX_WIND_KMH, "a wind speed", "km/h")
        for name in ("w20_m_s", "airspeed_m_s"):
            v = getattr(w, name, None)
            if v is not None:
                bound(f"wind.{name}", (v,), MAX_WIND_KMH / 3.6, "a wind speed", "m/s")
    ini = sc.initial
    bound("initial.position_m", ini.position_m, MAX_DISTANCE_M, "a distance from the origin", "m")
    bound("initial.velocity_m_s", ini.velocity_m_s, MAX_SPEED_M_S, "a speed", "m/s")
    bound("initial.body_rates_rad_s", ini.body_rates_rad_s, MAX_RATE_RAD_S, "a body rate", "rad/s")
    ref = sc.reference
    for name in ("target_m", "start_m", "center_m"):
        bound(f"reference.{name}", getattr(ref, name), MAX_DISTANCE_M, "a distance from the origin", "m")
    for name in ("radius_m", "altitude_m"):
        bound(f"reference.{name}", (getattr(ref, name),), MAX_DISTANCE_M, "a distance", "m")
    for k, row in enumerate(ref.waypoints):
        bound(f"reference.waypoints[{k}]", row[1:4], MAX_DISTANCE_M, "a distance from the origin", "m", 1)
    return out


def _parse_rates(value: Any, path: str, ctx: _Ctx) -> Any:
    """``rates``: the physics may not step slower than the controller, said as such (RatesConfig's own
    check is that the controller period is a multiple of the physics period, which implies it)."""
    if isinstance(value, Mapping):
        defaults = {f.name: f.default for f in dataclasses.fields(RatesConfig)}
        phys, ctrl = value.get("physics_hz", defaults["physics_hz"]), value.get("controller_hz",
                                                                              defaults["controller_hz"])
        if (all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (phys, ctrl))
                and math.isfinite(phys) and math.isfinite(ctrl) and phys < ctrl):
            return ctx.error(_join(path, "controller_hz"), ctrl,
                             f"a rate <= physics_hz ({phys:g} Hz): physics_hz >= controller_hz, the physics "
                             "cannot step slower than the controller (its period is a multiple of the "
                             "physics period)")
    return _build(RatesConfig, value, path, ctx)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One run, as written in a scenario YAML file (the top-level keys are the fields).

    ``vehicle`` is the nominal model the controller knows; the simulated plant
    is ``vehicle.perturbed(variations)`` (property ``plant``).
    """

    name: str
    description: str = ""
    duration_s: float
    seed: int = 0  # the single seed of the run: every RNG stream is derived from it
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    aero: AeroParams = field(default_factory=AeroParams)
    variations: ParameterFactors = field(default_factory=ParameterFactors)
    rates: RatesConfig = field(default_factory=RatesConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    esc: EscConfig = field(default_factory=EscConfig)
    motor_loop: MotorLoopGains = field(default_factory=MotorLoopGains)  # the ESC firmware's gains
    wind: WindConfig = field(default_factory=WindConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    initial: InitialState = field(default_factory=InitialState)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)  # MAVLink runs: per-link faults (bridge.faults)
    expect: tuple[Expectation, ...] = ()
    source_path: str = field(default="", metadata={"yaml": False})  # the file it was loaded from

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise _CrossFieldErrors(problems)

    def problems(self) -> list[ParamError]:
        """Every cross-field inconsistency, as ParamErrors whose field_name is a key path."""
        out: list[ParamError] = []
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            out.append(ParamError("duration_s", "a finite number of seconds > 0", self.duration_s))
        elif (abs(self.duration_s * 1e6 - round(self.duration_s * 1e6)) > 1e-3
              or round(self.duration_s * 1e6) % self.rates.controller_period_us):
            out.append(ParamError("duration_s", f"a whole number of controller periods "
                                  f"({self.rates.controller_period_us} us)", self.duration_s))
        elif self.duration_s > MAX_DURATION_S:
            out.append(ParamError("duration_s", f"at most {MAX_DURATION_S:g} s (bridge.scenario.MAX_DURATION_S)",
                                  self.duration_s))
        if self.seed < 0:
            out.append(ParamError("seed", "an integer >= 0", self.seed))
        seen = {q.field_name for q in out}
        out += [q for q in _limit_problems(self) if q.field_name not in seen]
        physics_us = self.rates.physics_period_us
        for path, rate in _rate_fields(self.sensors, "sensors"):
            if rate == 0:
                continue  # 0 Hz: the sensor is off
            try:
                p = period_us(rate, path)
            except ParamError as e:
                out.append(e)
                continue
            if p % physics_us:
                out.append(ParamError(path, f"a rate whose period is a multiple of the physics period "
                                      f"({physics_us} us at physics_hz {self.rates.physics_hz:g})", rate))
        try:
            check_hurwitz(self.controller.outer)
        except ParamError as e:
            out.append(ParamError(_join("controller.outer", e.field_name), e.expected, e.found))
        want = _ESC_MODE_FOR_CONTROLLER[self.controller.name]
        if self.esc.mode != want:
            out.append(ParamError("esc.mode", f"{want!r} for controller.name {self.controller.name!r} "
                                  f"(its output is meant for a {want} ESC)", self.esc.mode))
        return out

    @property
    def plant(self) -> VehicleParams:
        """The true simulated vehicle: the nominal model with the variations applied."""
        return self.vehicle.perturbed(self.variations)

    @property
    def sim_config(self) -> SimConfig:
        return SimConfig(rates=self.rates, ground=self.ground, esc=self.esc)

    @property
    def duration_us(self) -> int:
        return int(round(self.duration_s * 1e6))


def _parse_expect(value: Any, path: str, ctx: _Ctx) -> Any:
    """``expect: {metric: {max: .., min: .., equals: ..}, ...}`` -> tuple of Expectation."""
    if value is None:
        return ()
    if not isinstance(value, Mapping):
        return ctx.error(path, value, "a mapping of metric names to {max, min, equals}")
    out: list[Expectation] = []
    bad = False
    for metric, spec in value.items():
        sub = _join(path, str(metric))
        if metric not in METRIC_NAMES:
            close = _closest(str(metric), list(METRIC_NAMES))
            hint = f"did you mean {close[0]!r}?" if close else "see bridge.scenario.METRIC_NAMES"
            ctx.error(sub, metric, f"a metric name ({hint})")
            bad = True
            continue
        if spec is None:
            continue  # `metric: null` in a child file removes the parent's expectation
        if isinstance(spec, Mapping) and "metric" in spec:
            ctx.error(_join(sub, "metric"), "metric", "one of the keys max, min, equals")
            bad = True
            continue
        e = _build_dataclass(Expectation, {**spec, "metric": metric} if isinstance(spec, Mapping) else spec,
                             sub, ctx)
        if e is _BAD:
            bad = True
        else:
            out.append(e)
    return _BAD if bad else tuple(out)


_FIELD_PARSERS[(Scenario, "expect")] = _parse_expect
_FIELD_PARSERS[(Scenario, "rates")] = _parse_rates


# --------------------------------------------------------------------------- files, extends, overrides

def _display(path: Path) -> str:
    """A path as shown in messages: relative to the working directory when below it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


class _TooManyNodes(Exception):
    pass


def _node_lines(node: yaml.Node, path: str, lines: dict[str, int], leaves: set[str],
                dup: list[tuple[str, int]], budget: list[int] | None = None) -> None:
    """Line (1-based) of every key path in a composed YAML tree; duplicate keys into ``dup``.

    ``budget``: nodes left to visit (aliases are visited as expanded); _TooManyNodes when spent.
    """
    if budget is None:
        budget = [MAX_YAML_NODES]
    budget[0] -= 1
    if budget[0] < 0:
        raise _TooManyNodes
    if isinstance(node, yaml.MappingNode):
        seen: set[str] = set()
        for k, v in node.value:
            key = str(k.value)
            sub = _join(path, key)
            if key in seen:
                dup.append((sub, k.start_mark.line + 1))
            seen.add(key)
            lines[sub] = k.start_mark.line + 1
            _node_lines(v, sub, lines, leaves, dup, budget)
    else:
        leaves.add(path)
        if isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                sub = f"{path}[{i}]"
                lines[sub] = v.start_mark.line + 1
                _node_lines(v, sub, lines, leaves, dup, budget)


# origin of a key path: (file shown, line or None, how: "file" | "--set ...")
_Origin = tuple[str, "int | None", str]


_FILE_CACHE: dict[tuple, tuple[dict[str, Any], dict[str, _Origin], set[str]]] = {}
_FILE_CACHE_MAX = 64


def _read_file(path: Path, shown: str) -> tuple[dict[str, Any], dict[str, _Origin], set[str]]:
    """One YAML file -> (mapping, origin of each key path, leaf paths). Syntax errors name the line.

    A file read before and unchanged since (same size and mtime) comes from a cache, as a deep copy:
    a campaign loads the same scenario for every sample, and parsing it was half a sample's overhead.
    """
    try:
        st = path.stat()
        key: tuple | None = (str(path.resolve()), st.st_mtime_ns, st.st_size, shown)
    except OSError:
        key = None
    hit = _FILE_CACHE.get(key) if key is not None else None
    if hit is not None:
        return copy.deepcopy(hit)
    got = _read_file_uncached(path, shown)
    if key is not None:
        if len(_FILE_CACHE) >= _FILE_CACHE_MAX:
            _FILE_CACHE.clear()
        _FILE_CACHE[key] = copy.deepcopy(got)
    return got


def _read_file_uncached(path: Path, shown: str) -> tuple[dict[str, Any], dict[str, _Origin], set[str]]:
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise ScenarioError(shown, "", shown, "a readable scenario file", e.strerror or str(e)) from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(shown, "", f"a file of more than {MAX_FILE_BYTES} bytes",
                            f"a scenario file of at most {MAX_FILE_BYTES} bytes (bridge.scenario.MAX_FILE_BYTES)")
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise ScenarioError(shown, "", "binary data (a NUL byte)", "a YAML text file", f"byte {nul}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise ScenarioError(shown, "", f"byte 0x{raw[e.start]:02x}, not UTF-8", "a UTF-8 text file",
                            f"line {line}, byte {e.start}") from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        lines: dict[str, int] = {}
        leaves: set[str] = set()
        dup: list[tuple[str, int]] = []
        _node_lines(node, "", lines, leaves, dup)
        data = yaml.safe_load(text)
    except _TooManyNodes:
        raise ScenarioError(shown, "", f"more than {MAX_YAML_NODES} YAML nodes (aliases expanded)",
                            "a scenario of reasonable size (bridge.scenario.MAX_YAML_NODES)") from None
    except RecursionError:
        raise ScenarioError(shown, "", "nesting too deep to read", "a scenario nested a few levels deep") from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown line"
        raise ScenarioError(shown, "", f"{e.problem or e}", "valid YAML", where) from None
    except yaml.YAMLError as e:
        raise ScenarioError(shown, "", str(e), "valid YAML") from None
    if not isinstance(data, dict):
        raise ScenarioError(shown, "", data, "a mapping of scenario keys at the top level", "line 1")
    if dup:
        errs = [ScenarioError(shown, p, "a second value", "each key once per mapping", f"line {n}")
                for p, n in dup]
        raise ScenarioError(errs[0].file, errs[0].key_path, errs[0].found, errs[0].expected, errs[0].note, errs)
    return data, {p: (shown, n, "file") for p, n in lines.items()}, leaves


def _merge(base: dict[str, Any], child: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive merge: mappings merge key by key, every other child value replaces."""
    out = dict(base)
    for k, v in child.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _drop_under(origins: dict[str, _Origin], replaced: set[str]) -> dict[str, _Origin]:
    """Origins without the sub-paths of values that a later layer replaced whole."""
    def under(p: str) -> bool:
        return any(p.startswith(r + ".") or p.startswith(r + "[") for r in replaced)
    return {p: o for p, o in origins.items() if not under(p)}


def _load_tree(path: Path, stack: tuple[Path, ...]) -> tuple[dict[str, Any], dict[str, _Origin]]:
    shown = _display(path)
    resolved = path.resolve()
    if resolved in stack:
        chain = " -> ".join(_display(p) for p in (*stack, resolved))
        raise ScenarioError(_display(stack[-1]), "extends", shown, "a file that does not extend itself",
                            f"cycle: {chain}")
    data, origins, leaves = _read_file(path, shown)
    parents = data.pop("extends", None)
    ext_line = origins.pop("extends", (shown, None, "file"))[1]
    if parents is None:
        return data, origins
    if isinstance(parents, str):
        parents = [parents]
    if not (isinstance(parents, list) and parents and all(isinstance(p, str) for p in parents)):
        raise ScenarioError(shown, "extends", parents, "a file name (or a list of them), relative to this file",
                            f"line {ext_line}")
    merged: dict[str, Any] = {}
    merged_origins: dict[str, _Origin] = {}
    for parent in parents:  # several parents: later ones override earlier ones
        ppath = (path.parent / parent)
        if not ppath.is_file():
            raise ScenarioError(shown, "extends", parent, f"an existing file (looked for {_display(ppath)})",
                                f"line {ext_line}")
        pdata, porigins = _load_tree(ppath, (*stack, resolved))
        merged = _merge(merged, pdata)
        merged_origins.update(porigins)
    merged = _merge(merged, data)
    return merged, {**_drop_under(merged_origins, leaves), **origins}


def _apply_override(data: dict[str, Any], text: str, shown: str) -> tuple[str, bool]:
    """Apply one ``key.path=value`` in place; returns (key path, whether the value is a leaf)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ScenarioError(shown, key or "(override)", text, "an override of the form key.path=value",
                            f"--set {text}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as e:
        raise ScenarioError(shown, key, raw, "a YAML value", f"--set {text}: {e}") from None
    parts = key.split(".")
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        nxt = node.get(part) if isinstance(node, dict) else None
        if nxt is None:
            nxt = node[part] = {}  # unknown names are reported by the builder, with a suggestion
        elif not isinstance(nxt, dict):
            raise ScenarioError(shown, ".".join(parts[: i + 1]), nxt,
                                "a mapping (the override sets a key inside it)", f"--set {text}")
        node = nxt
    last = parts[-1]
    if isinstance(value, dict) and isinstance(node.get(last), dict):
        node[last] = _merge(node[last], value)
        return key, False
    node[last] = value
    return key, True


def load_scenario(path: str | os.PathLike[str], overrides: Sequence[str] = ()) -> Scenario:
    """Load, merge (``extends``), override (``key.path=value``) and validate one scenario file.

    Raises ScenarioError (every problem of the file in ``err.errors``).
    """
    p = Path(path)
    shown = _display(p)
    if not p.is_file():
        raise ScenarioError(shown, "", str(path), "an existing scenario file")
    data, origins = _load_tree(p, ())
    for text in overrides:
        key, leaf = _apply_override(data, text, shown)
        if leaf:
            origins = _drop_under(origins, {key})
        origins[key] = (f"--set {text}", None, "set")

    def origin(key_path: str) -> str:
        probe = key_path
        while True:
            if probe in origins:
                where, line, how = origins[probe]
                if how == "set":
                    return f"from {where}"
                return f"line {line}" if where == shown else f"line {line} of {where}"
            if not probe:
                return ""
            cut = max(probe.rfind("."), probe.rfind("["))
            probe = probe[:cut] if cut > 0 else ""

    ctx = _Ctx(shown, origin=origin)
    scenario = _build_dataclass(Scenario, data, "", ctx)
    _raise_if(ctx)
    return dataclasses.replace(scenario, source_path=str(p))


# --------------------------------------------------------------------------- back to plain data

def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.init and f.metadata.get("yaml", True)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The fully resolved scenario as plain YAML-able data (``load``-able again: a run's record)."""
    out = _plain(scenario)
    out["expect"] = {e.metric: {k: v for k, v in (("max", e.max), ("min", e.min), ("equals", e.equals))
                                if v is not None} for e in scenario.expect}
    return out
