"""Immutable configuration objects and the strict TOML preset loader.

Every number the pipeline uses lives in one of the frozen dataclasses below and is
bound from a preset file in ``presets/`` (one TOML table per dataclass). Each field
carries its unit, its allowed range and a one-line description in its metadata; the
loader rejects unknown keys, wrong types and out-of-range values with a
:class:`PresetError` that names the key (``trajectory.pieces``) and the allowed range.

Defaults are the paper's setup (Böhm et al., ICRA 2022, Sec. IV) and the AscTec
Hummingbird of RotorS; values the paper leaves open are marked "default" in their
description and documented in the README.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


def data_dir(name: str) -> Path:
    """A shipped data directory, ``presets``, ``static`` or ``vehicles``.

    A wheel carries them inside the package (``pyproject.toml`` maps the repository's top-level
    ``presets/``, ``static/`` and ``vehicles/`` to ``cop_app/presets``, ``cop_app/static`` and ``cop_app/vehicles``); a checkout or an
    editable install reads the repository's own.
    """
    package = Path(__file__).resolve().parent
    for candidate in (package / name, package.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"{name}/ is neither in {package} nor beside it: the installation is incomplete")


PRESET_DIR = data_dir("presets")
"""Presets shipped with COP Studio (``presets/*.toml``)."""

MODEL_VERSION = "cop-model-4"
"""Bumped whenever a change to the numerics changes results. Displayed as is; result keys use
:func:`model_version`, which adds a hash of :data:`RESULT_CONSTANTS`."""

RESULT_CONSTANTS: tuple[str, ...] = (
    "cop_app.planning.optimize.FIRST_STEP",
    "cop_app.planning.optimize.SOLVER_BACKOFF",
    "cop_app.planning.optimize.CAP_WEIGHTS",
    "cop_app.planning.optimize.CAP_RHO",
    "cop_app.planning.optimize.CAP_BACKOFF",
    "cop_app.planning.pipeline.SIS_WEIGHTS",
    "cop_app.planning.pipeline.COP_WEIGHTS",
    "cop_app.planning.pipeline.FILTER_RHO",
    "cop_app.core.envelope.FEASIBILITY_TOL",
    "cop_app.evaluation.monte_carlo.DIVERGED_ERROR_M",
    "cop_app.estimation.ekf.PARAM_RANDOM_WALK_REL",
    "cop_app.estimation.ekf.DIVERGENCE_FACTOR",
    "cop_app.estimation.evaluate.INITIAL_STATE_STD",
    "cop_app.estimation.evaluate.MIN_PARAM_STD_REL",
    "cop_app.app.workers.MC_FLIGHTS",
)
"""Module constants outside the :class:`Preset` that change results (``module.NAME``): their values
are hashed into :func:`model_version`, so editing one never reuses a stored result. A new such
constant is added here (``tests/test_config.py`` checks that every entry resolves)."""


def result_constants() -> dict[str, Any]:
    """The current value of every :data:`RESULT_CONSTANTS` entry (imports the modules that hold them).

    Raises:
        PresetError: an entry names a module or a constant that does not exist.
    """
    import importlib

    values = {}
    for dotted in RESULT_CONSTANTS:
        module, _, name = dotted.rpartition(".")
        try:
            values[dotted] = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as exc:
            raise PresetError(f"RESULT_CONSTANTS: {dotted} does not resolve ({exc})") from None
    return values


@functools.lru_cache(maxsize=1)
def model_version() -> str:
    """``MODEL_VERSION`` plus 8 hex digits of SHA-256 over :func:`result_constants` (JSON, sorted):
    the version that result keys (:meth:`Preset.problem_key`, the campaign's evaluation key) carry.

    Computed once per process; call ``model_version.cache_clear()`` after changing a constant at run
    time (tests do). Compiled-library keys carry a hash of the numerics' source instead
    (:mod:`cop_app.core.codegen`).
    """
    blob = json.dumps(result_constants(), sort_keys=True, default=float)
    return f"{MODEL_VERSION}+{hashlib.sha256(blob.encode()).hexdigest()[:8]}"


class InputError(ValueError):
    """Base of the errors caused by what a user gave (a preset, an option, a file to read): the command
    line shows these as one ``error: ...`` line, every other exception as a traceback (a bug)."""


class PresetError(InputError):
    """A preset (or a value set on the command line / in the UI) is invalid."""


def _f(default, lo=None, hi=None, unit="", doc="", choices=None, length=None):
    """A dataclass field with its allowed range, unit and description."""
    meta = {"lo": lo, "hi": hi, "unit": unit, "doc": doc, "choices": choices, "length": length}
    if isinstance(default, list | tuple):
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class VehicleParams:
    """One airframe: rigid body, rotor geometry and rotor limits; docs/DESIGN.md §2.

    The defaults are the AscTec Hummingbird (RotorS description files). Other airframes are data:
    ``vehicles/NAME.toml`` (see :func:`load_vehicle`), selected in a preset by ``vehicle = "NAME"``
    (or a path), or by ``[vehicle] airframe = "NAME"`` with some fields overridden.
    """

    airframe: str = _f("hummingbird", doc="name (or path) of the vehicle file the values come from (vehicles/*.toml)")
    layout: str = _f(
        "+",
        doc="rotor layout: '+' (1 front +x, 2 left +y, 3 back -x, 4 right -y) or 'x' (Crazyflie order: "
        "1 front-right, 2 back-right, 3 back-left, 4 front-left)",
        choices=("+", "x"),
    )
    mass_kg: float = _f(0.716, 0.005, 50.0, "kg", "total mass (body 0.68 + 4 rotors x 0.009)")
    inertia_kg_m2: tuple[float, ...] = _f(
        [0.007, 0.007, 0.012], 1e-5, 10.0, "kg m^2", "diagonal of the inertia J", length=3
    )
    arm_length_m: float = _f(0.17, 0.01, 2.0, "m", "rotor arm length l (centre of mass to rotor axis)")
    kf: float = _f(3.375e-4, 1e-7, 1e-1, "N/(rev/s)^2", "nominal rotor thrust coefficient")
    km: float = _f(0.016, 1e-4, 1.0, "m", "nominal drag-moment coefficient (yaw torque = km x thrust)")
    rotor_speed_min_rev_s: float = _f(0.0, 0.0, 500.0, "rev/s", "minimum rotor speed")
    rotor_speed_max_rev_s: float = _f(133.4, 1.0, 1000.0, "rev/s", "maximum rotor speed (838 rad/s)")
    gravity_m_s2: float = _f(9.81, 0.0, 30.0, "m/s^2", "gravitational acceleration")

    @property
    def p_nominal(self) -> np.ndarray:
        """(2,) nominal parameters (kf, km)."""
        return np.array([self.kf, self.km])

    @property
    def u_max(self) -> float:
        """Upper bound of the input u_i = omega_i^2, (rev/s)^2."""
        return self.rotor_speed_max_rev_s**2

    @property
    def u_min(self) -> float:
        """Lower bound of the input u_i = omega_i^2, (rev/s)^2."""
        return self.rotor_speed_min_rev_s**2


@dataclass(frozen=True)
class ControllerGains:
    """Lee et al. (2010) gains at force/torque level; docs/DESIGN.md §3."""

    k_r: float = _f(6.0, 0.0, 1e3, "N/m", "position gain")
    k_v: float = _f(4.7, 0.0, 1e3, "N s/m", "velocity gain")
    k_i: float = _f(1.0, 0.0, 1e3, "N/(m s)", "position-integrator gain")
    k_q: tuple[float, ...] = _f([2.0, 2.0, 0.5], 0.0, 1e3, "N m", "attitude gains", length=3)
    k_omega: tuple[float, ...] = _f([0.4, 0.4, 0.3], 0.0, 1e3, "N m s", "angular-rate gains", length=3)


@dataclass(frozen=True)
class TrajectorySetup:
    """Piecewise Bézier trajectory from hover at ``start`` to ``target`` (paper Sec. II-C, IV-A)."""

    duration_s: float = _f(20.0, 0.5, 600.0, "s", "trajectory duration T")
    pieces: int = _f(5, 1, 20, "", "number of Bézier pieces n")
    n_jc: int = _f(3, 2, 4, "", "joining conditions per way-point (3: quintic, C^2)")
    start: tuple[float, ...] = _f([0.0, 0.0, 0.0, 0.0], -1e3, 1e3, "m, rad", "start x, y, z, yaw (hover)", length=4)
    target: tuple[float, ...] | None = _f(
        None, -1e3, 1e3, "m, rad", "target x, y, z, yaw; omit for a seeded random target", length=4
    )
    target_seed: int = _f(0, 0, 2**31 - 1, "", "seed of the random target (paper: U(2,5), U(2,5), U(-0.5,1))")
    target_low: tuple[float, ...] = _f([2.0, 2.0, -0.5], -1e3, 1e3, "m", "random target lower corner", length=3)
    target_high: tuple[float, ...] = _f([5.0, 5.0, 1.0], -1e3, 1e3, "m", "random target upper corner", length=3)
    box_position_low: tuple[float, ...] = _f(
        [-1.0, -1.0, -1.5, -math.pi],
        -1e4,
        1e4,
        "m, rad",
        "admissible box A: interior way-point x, y, z, yaw low",
        length=4,
    )
    box_position_high: tuple[float, ...] = _f(
        [6.0, 6.0, 2.5, math.pi],
        -1e4,
        1e4,
        "m, rad",
        "admissible box A: interior way-point x, y, z, yaw high",
        length=4,
    )
    box_velocity: tuple[float, ...] = _f(
        [1.5, 1.5, 1.0, 1.0], 0.0, 1e3, "m/s, rad/s", "admissible box A: |first derivative| of x, y, z, yaw", length=4
    )
    box_acceleration: tuple[float, ...] = _f(
        [1.5, 1.5, 1.0, 1.0],
        0.0,
        1e3,
        "m/s^2, rad/s^2",
        "admissible box A: |second derivative| of x, y, z, yaw",
        length=4,
    )
    box_jerk: tuple[float, ...] = _f(
        [2.0, 2.0, 2.0, 2.0],
        0.0,
        1e3,
        "m/s^3, rad/s^3",
        "admissible box A: |third derivative| (n_jc = 4 only)",
        length=4,
    )
    end_tolerance_m: float = _f(0.01, 1e-5, 1.0, "m", "nominal flight must end within this distance of the target")
    end_offset_bound_m: float = _f(0.5, 0.0, 10.0, "m", "bound on the final way-point correction (preconditioning)")

    def resolved_target(self) -> np.ndarray:
        """(4,) target x, y, z [m] and yaw [rad]; the seeded random target when none is given."""
        if self.target is not None:
            return np.asarray(self.target, dtype=float)
        rng = np.random.default_rng(self.target_seed)
        xyz = rng.uniform(self.target_low, self.target_high)
        return np.array([*xyz, 0.0])

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """Admissible box of one interior way-point, each (4, n_jc): dims x, y, z, yaw by derivative order."""
        rates = [self.box_velocity, self.box_acceleration, self.box_jerk]
        high = np.column_stack([self.box_position_high, *rates[: self.n_jc - 1]])
        low = np.column_stack([self.box_position_low, *[-np.asarray(r) for r in rates[: self.n_jc - 1]]])
        return low, high


@dataclass(frozen=True)
class EnvelopeLimits:
    """Flight envelope: limits on the nominal closed-loop flight *and* its reference, at every
    integration sample (a documented deviation: the paper constrains only the rotor speeds).

    Each limit is a constraint of every optimisation (a Kreisselmeier-Steinhauser aggregate with
    an exact gradient, like the rotor limits); ``null`` (omitted from TOML: write the preset
    ``paper-literal``) or ``false`` switches it off. Defaults follow mav_trajectory_generation's
    feasibility-check defaults for a MAV of this class (v_max 3.5 m/s, mass-normalised thrust in
    [0.5 g, 1.5 g], roll/pitch and yaw rates pi/2 rad/s) and PX4's default maximum tilt
    (MPC_TILTMAX_AIR, 45 deg); the tracking-error bound is a choice of this tool.
    """

    flight_in_box: bool = _f(
        True, doc="keep the flight's and the reference's x, y, z inside box_position_low/high (false: off)"
    )
    tracking_error_max_m: float | None = _f(
        0.15, 1e-3, 100.0, "m", "max_t ||r(t) - r_d(t)|| of the nominal flight (null: off)"
    )
    speed_max_m_s: float | None = _f(3.5, 0.05, 100.0, "m/s", "speed of flight and reference (null: off)")
    acceleration_max_m_s2: float | None = _f(
        4.905, 0.05, 200.0, "m/s^2", "||acceleration|| of flight and reference; 0.5 g keeps thrust in [0.5 g, 1.5 g]"
    )
    tilt_max_deg: float | None = _f(45.0, 1.0, 89.0, "deg", "angle between body z and world z (null: off)")
    body_rate_xy_max_rad_s: float | None = _f(
        math.pi / 2, 0.01, 100.0, "rad/s", "roll/pitch rate of flight and reference (flatness) (null: off)"
    )
    yaw_rate_max_rad_s: float | None = _f(
        math.pi / 2, 0.01, 100.0, "rad/s", "body yaw rate omega_z of flight and reference (flatness) (null: off)"
    )

    @property
    def active(self) -> dict[str, float | bool]:
        """The limits that are on, by key."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not None and getattr(self, f.name) is not False
        }


@dataclass(frozen=True)
class IntegratorConfig:
    """Fixed-step RK4 for the closed loop and its sensitivities."""

    dt_s: float = _f(0.01, 1e-4, 0.05, "s", "RK4 step (stable up to about 0.05 s with the default gains)")


@dataclass(frozen=True)
class MetricOptions:
    """Options of F_Pi, F_Theta and F_E2LOG (paper Eqs. u_pi, u_theta, u_e2log; docs/DESIGN.md §5)."""

    sensitivity_scaling: str = _f(
        "relative", doc="'relative' (columns x p_c, default, a deviation) or 'raw' (paper)", choices=("relative", "raw")
    )
    e2log_window_s: float = _f(0.1, 1e-3, 10.0, "s", "E2LOG window H = Delta t")
    e2log_order: int = _f(4, 0, 6, "", "Lie-derivative order eta")
    e2log_variant: str = _f(
        "block", doc="'block': parameter block of W_O; 'schur': other states marginalised", choices=("block", "schur")
    )
    e2log_scaling: str = _f("relative", doc="'relative' (columns x p_c) or 'raw'", choices=("relative", "raw"))
    position_noise_m: float = _f(0.01, 1e-6, 10.0, "m", "position sensor std (default)")
    accel_noise_m_s2: float = _f(0.05, 1e-6, 10.0, "m/s^2", "accelerometer std (default)")
    gyro_noise_rad_s: float = _f(0.005, 1e-6, 10.0, "rad/s", "gyroscope std (default)")


@dataclass(frozen=True)
class PlanningOptions:
    """Optimiser settings of the COP pipeline (paper Sec. III-C; docs/DESIGN.md §6-7)."""

    optimizer: str = _f(
        "gradient",
        doc="'gradient' (NLopt LD_SLSQP, exact gradients) or 'cobyla' (paper)",
        choices=("gradient", "cobyla"),
    )
    rho: float = _f(1e-4, 1e-4, 1e-2, "", "augmentation rho of the Tchebycheff utility")
    rho_normalised: bool = _f(
        True, doc="divide each rho-sum term by |F^N - F^O| (default, a deviation; false: the paper's literal sum)"
    )
    max_evals: int = _f(200, 1, 100000, "", "objective evaluations per optimisation")
    max_time_s: float = _f(60.0, 0.1, 86400.0, "s", "wall-time limit per optimisation")
    precondition_max_evals: int = _f(60, 1, 100000, "", "evaluations of the preconditioning")
    precondition_start: str = _f(
        "line",
        doc="where preconditioning starts its projection: 'line' (the straight line, feasible; default) "
        "or 'random' (the random way-points themselves, the paper's literal path)",
        choices=("line", "random"),
    )
    precondition_method: str = _f(
        "gradient",
        doc="'gradient': precondition with SLSQP whatever optimizer the later stages use (default); "
        "'same': with planning.optimizer (COBYLA then gets max(precondition_max_evals, 4 n) evaluations)",
        choices=("gradient", "same"),
    )
    point_max_evals: int = _f(
        40, 1, 100000, "", "evaluations of a new (w, rho) Pareto point (warm-started from the nearest point)"
    )
    xtol_rel: float = _f(1e-6, 0.0, 1.0, "", "relative step tolerance")
    ftol_rel: float = _f(1e-7, 0.0, 1.0, "", "relative cost tolerance")
    rotor_margin: float = _f(0.02, 0.0, 0.5, "", "rotor-limit constraint margin (fraction of the range)")
    constraint_sharpness: float = _f(200.0, 1.0, 1e4, "", "Kreisselmeier-Steinhauser aggregation sharpness")
    seed: int = _f(0, 0, 2**31 - 1, "", "seed of the random initial way-points")
    init_spread: float = _f(
        0.3, 0.0, 1.0, "", "random initial way-points: fraction of the box around the straight line (1: whole box)"
    )
    filter_min_improvement: float = _f(
        0.01,
        0.0,
        0.5,
        "",
        "posterior filter: a_COP must lower U_SIS and F_E2LOG each by at least this fraction of INIT's value",
    )
    cop_mode: str = _f(
        "paper",
        doc="COP stage: 'paper' (run, then the posterior filter on its history) or 'constrained' (the filter's "
        "two conditions as constraints of the run, a deviation)",
        choices=("paper", "constrained"),
    )


@dataclass(frozen=True)
class EstimationOptions:
    """EKF evaluation (paper Sec. IV-B, estimation error); noise values are defaults."""

    runs: int = _f(10, 1, 1000, "", "EKF runs per trajectory")
    initial_spread: float = _f(0.3, 0.0, 0.9, "", "initial kf, km guesses truth x (1 + U(-s, s))")
    rate_hz: float = _f(100.0, 1.0, 1000.0, "Hz", "IMU / position / EKF rate")
    rotor_noise_rev_s: float = _f(0.5, 0.0, 50.0, "rev/s", "std of the measured rotor speeds")
    iterations: int = _f(1, 1, 10, "", "EKF update iterations (1: EKF, >1: iterated EKF)")
    seed: int = _f(1, 0, 2**31 - 1, "", "seed of the estimation runs")


@dataclass(frozen=True)
class EvaluationOptions:
    """Monte-Carlo tracking evaluation (paper Sec. IV-B, Fig. 4)."""

    flights: int = _f(30, 1, 10000, "", "perturbed flights per trajectory and level")
    levels: tuple[float, ...] = _f([0.01, 0.05], 0.0, 0.5, "", "relative perturbation levels sigma")
    distribution: str = _f("uniform", doc="'uniform' U(-s, s) or 'normal' N(0, s)", choices=("uniform", "normal"))
    seed: int = _f(2, 0, 2**31 - 1, "", "seed of the perturbations")


@dataclass(frozen=True)
class Preset:
    """A whole problem: one TOML file in ``presets/``."""

    name: str
    description: str = ""
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    controller: ControllerGains = field(default_factory=ControllerGains)
    trajectory: TrajectorySetup = field(default_factory=TrajectorySetup)
    envelope: EnvelopeLimits = field(default_factory=EnvelopeLimits)
    integrator: IntegratorConfig = field(default_factory=IntegratorConfig)
    metrics: MetricOptions = field(default_factory=MetricOptions)
    planning: PlanningOptions = field(default_factory=PlanningOptions)
    estimation: EstimationOptions = field(default_factory=EstimationOptions)
    evaluation: EvaluationOptions = field(default_factory=EvaluationOptions)

    @property
    def steps(self) -> int:
        """Number of RK4 steps N = T / dt."""
        return int(round(self.trajectory.duration_s / self.integrator.dt_s))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def problem_key(self) -> str:
        """Content hash of everything that changes planning results, plus :func:`model_version`."""
        d = self.to_dict()
        for k in ("name", "description", "estimation", "evaluation"):
            d.pop(k)
        d["trajectory"]["target"] = [float(v) for v in self.trajectory.resolved_target()]
        for k in ("target_seed", "target_low", "target_high"):  # only how a random target was drawn
            d["trajectory"].pop(k)
        blob = json.dumps([model_version(), d], sort_keys=True, default=float)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def with_changes(self, **sections: Mapping[str, Any]) -> Preset:
        """A copy with some fields of some sections replaced, validated like a preset file."""
        d = self.to_dict()
        for section, values in sections.items():
            if section not in d or not isinstance(d[section], dict):
                raise PresetError(f"unknown section '{section}'")
            d[section].update(values)
        return preset_from_dict(d)


_SECTIONS = {
    "vehicle": VehicleParams,
    "controller": ControllerGains,
    "trajectory": TrajectorySetup,
    "envelope": EnvelopeLimits,
    "integrator": IntegratorConfig,
    "metrics": MetricOptions,
    "planning": PlanningOptions,
    "estimation": EstimationOptions,
    "evaluation": EvaluationOptions,
}


def describe_range(f: dataclasses.Field) -> str:
    """Human-readable allowed values of a field, for error messages and docs."""
    m = f.metadata
    if m.get("choices"):
        return "one of " + ", ".join(repr(c) for c in m["choices"])
    lo, hi = m.get("lo"), m.get("hi")
    unit = f" {m['unit']}" if m.get("unit") else ""
    if lo is None and hi is None:
        return "any value"
    return f"[{lo:g}, {hi:g}]{unit}"


def _check_number(key: str, value: Any, f: dataclasses.Field, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PresetError(f"{key}: expected a number in {describe_range(f)}, got {_short(value)}")
    if isinstance(value, int) and abs(value) > 2**63:  # beyond float range checks (and int64)
        raise PresetError(f"{key}: {_short(value)} is outside the allowed range {describe_range(f)}")
    if integer and not float(value).is_integer():
        raise PresetError(f"{key}: expected an integer in {describe_range(f)}, got {_short(value)}")
    lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
    if not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise PresetError(f"{key}: {_short(value)} is outside the allowed range {describe_range(f)}")
    return int(value) if integer else float(value)


def _short(value: Any, limit: int = 40) -> str:
    """``repr(value)`` cut to ``limit`` characters (a 400-digit integer stays a one-line message)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 3]}... ({len(text)} characters)"


def _build_section(cls: type, values: Mapping[str, Any], prefix: str):
    if not isinstance(values, Mapping):
        raise PresetError(f"{prefix}: expected a table, got {values!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise PresetError(f"{prefix}.{unknown[0]}: unknown key; allowed keys: {', '.join(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in values.items():
        f, key, hint = fields[name], f"{prefix}.{name}", hints[name]
        if value is None and type(None) in typing.get_args(hint):
            kwargs[name] = None
        elif hint is bool:
            if not isinstance(value, bool):
                raise PresetError(f"{key}: expected true or false, got {value!r}")
            kwargs[name] = value
        elif hint is str:
            choices = f.metadata.get("choices")
            if not isinstance(value, str) or (choices and value not in choices):
                raise PresetError(f"{key}: {value!r} is not allowed; expected {describe_range(f)}")
            kwargs[name] = value
        elif hint in (int, float):
            kwargs[name] = _check_number(key, value, f, hint is int)
        elif typing.get_args(hint) and set(typing.get_args(hint)) <= {float, type(None)}:
            # an optional limit: a number in range, or false (TOML has no null) to switch it off
            kwargs[name] = None if value is False else _check_number(key, value, f, False)
        else:  # tuple of floats, possibly optional
            if not isinstance(value, list | tuple):
                raise PresetError(f"{key}: expected a list of numbers in {describe_range(f)}, got {value!r}")
            n = f.metadata.get("length")
            if n is not None and len(value) != n:
                raise PresetError(f"{key}: expected {n} numbers, got {len(value)}")
            if n is None and len(value) == 0:
                raise PresetError(f"{key}: expected at least one number")
            kwargs[name] = tuple(_check_number(f"{key}[{i}]", v, f, False) for i, v in enumerate(value))
    return cls(**kwargs)


def preset_from_dict(data: Mapping[str, Any]) -> Preset:
    """Validate a parsed preset; raises :class:`PresetError` naming the offending key."""
    if not isinstance(data, Mapping):
        raise PresetError("preset: expected a table")
    allowed = {"name", "description", *_SECTIONS}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise PresetError(f"{unknown[0]}: unknown key; allowed top-level keys: {', '.join(sorted(allowed))}")
    name = data.get("name", "unnamed")
    if not isinstance(name, str) or not name:
        raise PresetError(f"name: expected a non-empty string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise PresetError(f"description: expected a string, got {description!r}")
    data = _resolve_vehicle(data)
    sections = {k: _build_section(cls, data.get(k, {}), k) for k, cls in _SECTIONS.items()}
    preset = Preset(name=name, description=description, **sections)
    _check_consistency(preset)
    return preset


MAX_STEPS = 20_000
"""Work budget: RK4 steps of one flight, T / dt (the paper's setup: 2000)."""
MAX_PLAN_STEPS = 1_000_000_000
"""Work budget: integration steps of one plan, T/dt x (5 x planning.max_evals + planning.precondition_max_evals)
(paper: 2.1e6); every evaluation integrates the flight with its sensitivities."""
MAX_MONTE_CARLO_STEPS = 10_000_000
"""Work budget: steps of the Monte-Carlo evaluation of one trajectory, evaluation.flights x levels x T/dt
(paper: 1.2e5)."""
MAX_EKF_STEPS = 5_000_000
"""Work budget: filter steps of the EKF evaluation of one trajectory, estimation.runs x T x rate_hz
(paper: 2e4)."""
MAX_CAMPAIGN_TARGETS = 1000
"""Work budget: targets of one campaign (paper: 20); each target is a whole plan and its evaluation."""


def check_work_budget(p: Preset) -> None:
    """Refuse a preset whose work exceeds the budget above, from its numbers alone (nothing is allocated).

    Raises:
        PresetError: naming the product, the keys it comes from, and the limit.
    """
    t, pl = p.trajectory, p.planning
    steps = t.duration_s / p.integrator.dt_s
    if steps > MAX_STEPS:
        raise PresetError(
            f"work budget: T/dt = trajectory.duration_s {t.duration_s:g} s / integrator.dt_s {p.integrator.dt_s:g} s "
            f"= {steps:.0f} steps per flight exceeds {MAX_STEPS}; use a larger dt or a shorter duration"
        )
    plan_steps = steps * (5 * pl.max_evals + pl.precondition_max_evals)
    if plan_steps > MAX_PLAN_STEPS:
        raise PresetError(
            f"work budget: T/dt x (5 x planning.max_evals + planning.precondition_max_evals) = {plan_steps:.3g} "
            f"integration steps per plan exceeds {MAX_PLAN_STEPS:.3g}; lower planning.max_evals"
        )
    mc = p.evaluation.flights * len(p.evaluation.levels) * steps
    if mc > MAX_MONTE_CARLO_STEPS:
        raise PresetError(
            f"work budget: evaluation.flights {p.evaluation.flights} x {len(p.evaluation.levels)} evaluation.levels "
            f"x {steps:.0f} steps = {mc:.3g} Monte-Carlo steps exceeds {MAX_MONTE_CARLO_STEPS:.3g}; "
            "lower evaluation.flights"
        )
    ekf = p.estimation.runs * t.duration_s * p.estimation.rate_hz
    if ekf > MAX_EKF_STEPS:
        raise PresetError(
            f"work budget: estimation.runs {p.estimation.runs} x trajectory.duration_s {t.duration_s:g} s x "
            f"estimation.rate_hz {p.estimation.rate_hz:g} = {ekf:.3g} EKF steps exceeds {MAX_EKF_STEPS:.3g}; "
            "lower estimation.runs or estimation.rate_hz"
        )


def check_campaign_targets(n: Any, name: str = "--targets") -> int:
    """A campaign's number of targets: an integer in [1, MAX_CAMPAIGN_TARGETS], else :class:`PresetError`."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= MAX_CAMPAIGN_TARGETS:
        raise PresetError(f"{name}: expected an integer in [1, {MAX_CAMPAIGN_TARGETS}] (work budget), got {_short(n)}")
    return int(n)


def _check_consistency(p: Preset) -> None:
    t, v = p.trajectory, p.vehicle
    check_work_budget(p)
    steps = t.duration_s / p.integrator.dt_s
    if abs(steps - round(steps)) > 1e-6:
        raise PresetError(f"integrator.dt_s: {p.integrator.dt_s} must divide trajectory.duration_s = {t.duration_s}")
    if round(steps) % t.pieces:
        raise PresetError("integrator.dt_s: the number of steps T/dt must be a multiple of trajectory.pieces")
    win = p.metrics.e2log_window_s / p.integrator.dt_s
    if abs(win - round(win)) > 1e-6 or round(steps) % round(win):
        raise PresetError("metrics.e2log_window_s: must be a multiple of integrator.dt_s that divides the duration")
    if v.rotor_speed_min_rev_s >= v.rotor_speed_max_rev_s:
        raise PresetError("vehicle.rotor_speed_min_rev_s: must be below vehicle.rotor_speed_max_rev_s")
    hover_u = v.mass_kg * v.gravity_m_s2 / (4 * v.kf)
    if not v.u_min < hover_u < v.u_max:
        raise PresetError(
            f"vehicle.rotor_speed_max_rev_s: hover needs {math.sqrt(hover_u):.1f} rev/s, outside "
            f"[{v.rotor_speed_min_rev_s}, {v.rotor_speed_max_rev_s}]"
        )
    lo, hi = t.box()
    if np.any(lo > hi):
        raise PresetError("trajectory.box_position_low: must not exceed trajectory.box_position_high")
    check_target(p, t.resolved_target())


def check_target(p: Preset, target: np.ndarray, name: str = "trajectory.target") -> None:
    """Raise :class:`PresetError` if the target is outside the admissible box's position/yaw range."""
    t = p.trajectory
    lo, hi = np.asarray(t.box_position_low), np.asarray(t.box_position_high)
    target = np.asarray(target, dtype=float)
    if target.shape != (4,) or not np.all(np.isfinite(target)):
        raise PresetError(f"{name}: expected 4 finite numbers x, y, z, yaw")
    for i, axis in enumerate("x y z yaw".split()):
        if not lo[i] <= target[i] <= hi[i]:
            raise PresetError(f"{name}: {axis} = {target[i]:g} is outside the admissible box [{lo[i]:g}, {hi[i]:g}]")


def available_presets() -> list[str]:
    """Names of the presets shipped in ``presets/``."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


MAX_PRESET_BYTES = 1_000_000
"""A preset file is a few kB; anything above this is refused unread."""


def load_preset(name_or_path: str | Path) -> Preset:
    """Load a preset by name (``presets/NAME.toml``) or path, with strict validation."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PRESET_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise PresetError(f"preset: no preset '{name_or_path}'; available: {', '.join(available_presets())}")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise PresetError(f"preset {path}: cannot read it: {exc.strerror or exc}") from None
    if len(raw) > MAX_PRESET_BYTES:
        raise PresetError(f"preset {path}: {len(raw)} bytes; a preset file has at most {MAX_PRESET_BYTES}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PresetError(f"preset {path}: not a text (UTF-8) file: {exc.reason} at byte {exc.start}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PresetError(f"preset {path.name}: not valid TOML: {exc}") from None
    except RecursionError:
        raise PresetError(f"preset {path.name}: not valid TOML: nested too deeply") from None
    if not data:
        raise PresetError(
            f"preset {path}: the file holds no settings; copy one of presets/ ({', '.join(available_presets())})"
        )
    data.setdefault("name", path.stem)
    return preset_from_dict(data)


# ------------------------------------------------------------------------------------------------ vehicle files
@dataclass(frozen=True)
class VehicleFile:
    """An airframe as data (``vehicles/NAME.toml``): its parameters, default gains and the source of each number."""

    name: str = field(metadata={"doc": "the airframe's name (the file's ``name``, else its stem)"})
    description: str = field(metadata={"doc": "one line on the airframe"})
    vehicle: VehicleParams = field(metadata={"doc": "the file's [vehicle] table"})
    controller: ControllerGains = field(metadata={"doc": "the file's [controller] table: the airframe's default gains"})
    sources: Mapping[str, str] = field(
        metadata={"doc": "the file's [sources]: {'vehicle.mass_kg': where the number comes from, ...}"}
    )
    path: Path = field(metadata={"doc": "the file read"})


def vehicle_dir() -> Path:
    """The shipped vehicle files (``vehicles/``; ``cop_app/vehicles`` in a wheel)."""
    return data_dir("vehicles")


def available_vehicles() -> list[str]:
    """Names of the vehicle files shipped in ``vehicles/``."""
    return sorted(p.stem for p in vehicle_dir().glob("*.toml"))


def _vehicle_path(name_or_path: str | Path, key: str) -> Path:
    text = str(name_or_path)
    path = Path(text)
    if not path.suffix and "/" not in text:
        path = vehicle_dir() / f"{text}.toml"
    if not path.is_file():
        raise PresetError(f"{key}: no vehicle file '{text}'; available: {', '.join(available_vehicles())} or a path")
    return path


def _read_vehicle_tables(name_or_path: str | Path, key: str = "vehicle") -> tuple[Path, dict[str, Any]]:
    path = _vehicle_path(name_or_path, key)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise PresetError(f"{key}: vehicle file {path.name} is not valid TOML: {exc}") from None
    allowed = {"name", "description", "vehicle", "controller", "sources"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise PresetError(
            f"{key}: vehicle file {path.name}: unknown key '{unknown[0]}'; allowed: {', '.join(sorted(allowed))}"
        )
    for table in ("vehicle", "controller", "sources"):
        if not isinstance(data.get(table, {}), Mapping):
            raise PresetError(f"{key}: vehicle file {path.name}: '{table}' must be a table")
    if "airframe" in data.get("vehicle", {}):
        raise PresetError(f"{key}: vehicle file {path.name}: vehicle.airframe is set by the file's name, not in it")
    return path, data


def load_vehicle(name_or_path: str | Path) -> VehicleFile:
    """Load a vehicle file by name (``vehicles/NAME.toml``) or path, validated like a preset's sections.

    Raises:
        PresetError: naming the file and key for an unknown key, a value out of range or a missing file.
    """
    path, data = _read_vehicle_tables(name_or_path)
    airframe = str(name_or_path)
    vehicle = _build_section(VehicleParams, {**data.get("vehicle", {}), "airframe": airframe}, f"{path.name}: vehicle")
    controller = _build_section(ControllerGains, data.get("controller", {}), f"{path.name}: controller")
    sources = data.get("sources", {})
    if not all(isinstance(v, str) for v in sources.values()):
        raise PresetError(f"vehicle file {path.name}: every sources entry must be a string")
    return VehicleFile(
        name=str(data.get("name", path.stem)),
        description=str(data.get("description", "")),
        vehicle=vehicle,
        controller=controller,
        sources=dict(sources),
        path=path,
    )


def _resolve_vehicle(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """Expand ``vehicle = "NAME"`` / ``[vehicle] airframe = "NAME"`` into the file's values (preset values win).

    The vehicle file's ``[controller]`` gains are the defaults of the preset's ``[controller]`` table.
    """
    vehicle = data.get("vehicle", {})
    if isinstance(vehicle, str):
        vehicle = {"airframe": vehicle}
    if not isinstance(vehicle, Mapping) or "airframe" not in vehicle:
        return data
    airframe = vehicle["airframe"]
    if not isinstance(airframe, str) or not airframe:
        raise PresetError(f"vehicle.airframe: expected a vehicle name ({', '.join(available_vehicles())}) or a path")
    _, file_data = _read_vehicle_tables(airframe, "vehicle.airframe")
    controller = data.get("controller", {})
    if not isinstance(controller, Mapping):
        raise PresetError(f"controller: expected a table, got {controller!r}")
    out = dict(data)
    out["vehicle"] = {**file_data.get("vehicle", {}), **vehicle}
    out["controller"] = {**file_data.get("controller", {}), **controller}
    return out
