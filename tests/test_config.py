"""Tests of the strict preset loader and the frozen configuration objects (:mod:`cop_app.config`).

Oracles: every malformed preset is written out as a TOML file (or a dict) by hand, and the error
message must name the offending key *and* what would have been allowed (the range, the choices, the
length), so a user can fix the file without reading the source. The meta-test reads the dataclass
metadata, python-control style: every public parameter carries a description.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
from pathlib import Path

import numpy as np
import pytest

from cop_app import config
from cop_app.config import (
    PRESET_DIR,
    Preset,
    PresetError,
    available_presets,
    describe_range,
    load_preset,
    preset_from_dict,
)

SHIPPED = ("paper", "demo", "aggressive")


def _field(cls: type, name: str) -> dataclasses.Field:
    return {f.name: f for f in dataclasses.fields(cls)}[name]


def _write(tmp_path: Path, text: str, name: str = "broken.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------------------- shipped presets
def test_shipped_presets_are_the_documented_three():
    assert set(SHIPPED) <= set(available_presets())
    assert sorted(p.stem for p in PRESET_DIR.glob("*.toml")) == available_presets()


@pytest.mark.parametrize("name", sorted(set(SHIPPED) | set(available_presets())))
def test_every_shipped_preset_loads_and_is_consistent(name):
    p = load_preset(name)
    assert p.name == name
    assert p.description, f"preset {name} has no description (the CLI's 'presets' lists it)"
    # T / dt is an integer multiple of the number of pieces, the E2LOG window divides T
    assert math.isclose(p.steps * p.integrator.dt_s, p.trajectory.duration_s, rel_tol=1e-12)
    assert p.steps % p.trajectory.pieces == 0
    # loading by path gives the same object as loading by name
    assert load_preset(PRESET_DIR / f"{name}.toml") == p
    target = p.trajectory.resolved_target()
    lo, hi = p.trajectory.box_position_low, p.trajectory.box_position_high
    assert all(lo[i] <= target[i] <= hi[i] for i in range(4))


def test_paper_preset_is_the_paper_setup(paper_preset):
    t = paper_preset.trajectory
    assert (t.duration_s, t.pieces, t.n_jc) == (20.0, 5, 3)
    assert paper_preset.planning.rho == 1e-4
    # seeded random target in U(2,5) x U(2,5) x U(-0.5,1) (paper Sec. IV-A), yaw 0
    x, y, z, yaw = t.resolved_target()
    assert 2 <= x <= 5 and 2 <= y <= 5 and -0.5 <= z <= 1 and yaw == 0.0
    # AscTec Hummingbird (docs/DESIGN.md §2): u_max = 133.4^2 (rev/s)^2, hover about 72 rev/s
    v = paper_preset.vehicle
    assert v.u_max == pytest.approx(133.4**2)
    assert math.sqrt(v.mass_kg * v.gravity_m_s2 / (4 * v.kf)) == pytest.approx(72.1, abs=0.1)


# -------------------------------------------------------------------------------------- malformed presets
# (TOML text, key the message must name, what else it must say: the allowed range / values / length)
MALFORMED = {
    "unknown key in a section": ("[trajectory]\npeices = 5\n", "trajectory.peices", "pieces"),
    "unknown section": ("[trajectroy]\npieces = 5\n", "trajectroy", "trajectory"),
    "wrong type (string for int)": ('[trajectory]\npieces = "5"\n', "trajectory.pieces", "[1, 20]"),
    "wrong type (bool for float)": ("[vehicle]\nmass_kg = true\n", "vehicle.mass_kg", "[0.005, 50] kg"),
    "non-integer for int": ("[trajectory]\npieces = 2.5\n", "trajectory.pieces", "[1, 20]"),
    "out of range (low)": ("[trajectory]\npieces = 0\n", "trajectory.pieces", "[1, 20]"),
    "out of range (high)": ("[trajectory]\npieces = 21\n", "trajectory.pieces", "[1, 20]"),
    "out of range float": ("[integrator]\ndt_s = 0.1\n", "integrator.dt_s", "[0.0001, 0.05] s"),
    "out of range rho": ("[planning]\nrho = 0.5\n", "planning.rho", "[0.0001, 0.01]"),
    "list entry out of range": (
        "[controller]\nk_q = [2.0, -1.0, 0.5]\n",
        "controller.k_q[1]",
        "[0, 1000] N m",
    ),
    "list of wrong length": ("[trajectory]\nstart = [0.0, 0.0, 0.0]\n", "trajectory.start", "4"),
    "scalar for a list": ("[vehicle]\ninertia_kg_m2 = 0.007\n", "vehicle.inertia_kg_m2", "[1e-05, 10] kg m^2"),
    "bad choice string": ('[planning]\noptimizer = "adam"\n', "planning.optimizer", "'gradient', 'cobyla'"),
    "bad choice (metrics)": ('[metrics]\ne2log_variant = "full"\n', "metrics.e2log_variant", "'block', 'schur'"),
    "string for a bool": ('[planning]\nrho_normalised = "yes"\n', "planning.rho_normalised", "true or false"),
    "dt does not divide T": ("[integrator]\ndt_s = 0.03\n", "integrator.dt_s", "trajectory.duration_s"),
    "section not a table": ("trajectory = 5\n", "trajectory", "table"),
    "target outside the box": ("[trajectory]\ntarget = [9.0, 1.0, 0.5, 0.0]\n", "trajectory.target", "[-1, 6]"),
    "rotor max below hover": ("[vehicle]\nrotor_speed_max_rev_s = 60.0\n", "vehicle.rotor_speed_max_rev_s", "72"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_preset_error_names_the_key_and_the_allowed_values(case, tmp_path):
    extra, key, allowed = MALFORMED[case]
    path = _write(tmp_path, extra)
    with pytest.raises(PresetError) as info:
        load_preset(path)
    message = str(info.value)
    assert key in message, f"{case}: message does not name {key!r}: {message}"
    assert allowed in message, f"{case}: message does not state the allowed {allowed!r}: {message}"
    assert "\n" not in message, "one line, for the CLI's 'error: ...'"


def test_an_empty_preset_is_the_documented_defaults():
    """The malformed files above carry one bad line each: the rest is the (valid) defaults."""
    p = preset_from_dict({})
    assert p.trajectory == config.TrajectorySetup() and p.planning == config.PlanningOptions()
    assert (p.trajectory.duration_s, p.integrator.dt_s) == (20.0, 0.01)


def test_invalid_toml_is_a_preset_error_naming_the_file(tmp_path):
    path = _write(tmp_path, "[trajectory\npieces = 5\n", "garbled.toml")
    with pytest.raises(PresetError, match=r"garbled\.toml.*not valid TOML"):
        load_preset(path)


def test_unknown_preset_name_lists_the_available_ones():
    with pytest.raises(PresetError) as info:
        load_preset("no-such-preset")
    assert "no-such-preset" in str(info.value)
    for name in SHIPPED:
        assert name in str(info.value)


@pytest.mark.parametrize(
    "data, key",
    [
        ({"name": ""}, "name"),
        ({"name": 3}, "name"),
        ({"description": ["x"]}, "description"),
        ({"trajectory": {"levels": [0.1]}}, "trajectory.levels"),
        ({"evaluation": {"levels": []}}, "evaluation.levels"),
        ({"evaluation": {"levels": [0.01, 0.9]}}, "evaluation.levels[1]"),
        ({"vehicle": {"kf": math.nan}}, "vehicle.kf"),
        ({"vehicle": {"rotor_speed_min_rev_s": 200.0}}, "vehicle.rotor_speed_min_rev_s"),
        ({"trajectory": {"box_position_low": [7.0, -1.0, -1.5, -3.0]}}, "trajectory.box_position_low"),
        ({"metrics": {"e2log_window_s": 0.015}}, "metrics.e2log_window_s"),
    ],
)
def test_preset_from_dict_rejects_with_the_key(data, key):
    with pytest.raises(PresetError) as info:
        preset_from_dict(data)
    assert str(info.value).startswith(key), str(info.value)


def test_a_valid_dict_binds_types():
    p = preset_from_dict({"trajectory": {"pieces": 4.0, "start": [0, 0, 0, 0]}, "planning": {"max_evals": 10}})
    assert p.trajectory.pieces == 4 and type(p.trajectory.pieces) is int
    assert p.trajectory.start == (0.0, 0.0, 0.0, 0.0) and all(type(v) is float for v in p.trajectory.start)
    assert type(p.planning.max_evals) is int
    assert p.name == "unnamed"


def test_configuration_is_frozen(demo_preset):
    with pytest.raises(dataclasses.FrozenInstanceError):
        demo_preset.trajectory.pieces = 7  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        demo_preset.name = "x"  # type: ignore[misc]


# -------------------------------------------------------------------------------------------- meta-tests
def _config_dataclasses() -> list[type]:
    return [
        obj
        for _, obj in inspect.getmembers(config, inspect.isclass)
        if dataclasses.is_dataclass(obj) and obj.__module__ == config.__name__
    ]


def test_every_section_is_a_dataclass_of_config():
    """So the meta-test below, which walks the module's dataclasses, covers every preset table."""
    assert set(config._SECTIONS.values()) <= set(_config_dataclasses()) - {Preset}
    assert {f.name for f in dataclasses.fields(Preset)} == {"name", "description", *config._SECTIONS}


@pytest.mark.parametrize("cls", [c for c in _config_dataclasses() if c is not Preset], ids=lambda c: c.__name__)
def test_every_parameter_is_documented(cls):
    """python-control's habit: every public parameter has a description (and a sane range)."""
    assert inspect.getdoc(cls), f"{cls.__name__} has no docstring"
    for f in dataclasses.fields(cls):
        doc = f.metadata.get("doc", "")
        assert isinstance(doc, str) and doc.strip(), f"{cls.__name__}.{f.name} has no 'doc' metadata"
        m = f.metadata
        if m.get("choices"):
            assert f.default in m["choices"], f"{cls.__name__}.{f.name}: default not among the choices"
        elif m.get("lo") is not None:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            values = default if isinstance(default, tuple) else (default,)
            for v in values:
                if v is not None:
                    assert m["lo"] <= v <= m["hi"], f"{cls.__name__}.{f.name}: default {v} outside its range"
            if m.get("length") is not None and default is not None:
                assert len(default) == m["length"]
        assert describe_range(f)


def test_every_preset_section_is_documented():
    """Preset's own fields are sections (documented by their class) plus name and description."""
    for f in dataclasses.fields(Preset):
        if f.name in config._SECTIONS:
            assert inspect.getdoc(config._SECTIONS[f.name])


def test_describe_range_mentions_units_and_choices():
    assert describe_range(_field(config.IntegratorConfig, "dt_s")) == "[0.0001, 0.05] s"
    assert describe_range(_field(config.PlanningOptions, "optimizer")) == "one of 'gradient', 'cobyla'"


# ----------------------------------------------------------------------------------------------- problem key
def test_problem_key_changes_with_target_and_planning_but_not_labels(demo_preset):
    key = demo_preset.problem_key()
    assert re.fullmatch(r"[0-9a-f]{16}", key)
    assert load_preset("demo").problem_key() == key, "deterministic across loads"

    renamed = preset_from_dict({**demo_preset.to_dict(), "name": "other", "description": "else"})
    assert renamed.problem_key() == key
    for section, change in [
        ("evaluation", {"flights": 7}),
        ("evaluation", {"levels": [0.02]}),
        ("evaluation", {"seed": 99}),
        ("estimation", {"runs": 3}),
        ("estimation", {"rotor_noise_rev_s": 1.0}),
    ]:
        assert demo_preset.with_changes(**{section: change}).problem_key() == key, (section, change)

    for section, change in [
        ("trajectory", {"target": [1.5, 1.0, 0.6, 0.5]}),
        ("trajectory", {"target": [1.5, 1.0, 0.5, 0.0]}),
        ("trajectory", {"end_tolerance_m": 0.02}),
        ("planning", {"optimizer": "cobyla"}),
        ("planning", {"rho": 1e-3}),
        ("planning", {"rho_normalised": False}),
        ("planning", {"max_evals": 151}),
        ("planning", {"seed": 1}),
        ("planning", {"init_spread": 0.5}),
        ("metrics", {"e2log_order": 2}),
        ("vehicle", {"mass_kg": 0.7}),
        ("integrator", {"dt_s": 0.01}),
    ]:
        assert demo_preset.with_changes(**{section: change}).problem_key() != key, (section, change)


def test_problem_key_of_a_random_target_follows_its_seed(paper_preset):
    key = paper_preset.problem_key()
    other = paper_preset.with_changes(trajectory={"target_seed": 1})
    assert other.problem_key() != key
    assert list(other.trajectory.resolved_target()) != list(paper_preset.trajectory.resolved_target())
    # fixing the seeded target explicitly describes the same problem's target
    fixed = paper_preset.with_changes(trajectory={"target": list(paper_preset.trajectory.resolved_target())})
    assert list(fixed.trajectory.resolved_target()) == list(paper_preset.trajectory.resolved_target())
    assert fixed.problem_key() == key


# ---------------------------------------------------------------------------------------------- with_changes
def test_with_changes_returns_a_validated_copy(demo_preset):
    p = demo_preset.with_changes(trajectory={"pieces": 2}, planning={"rho": 1e-3})
    assert (p.trajectory.pieces, p.planning.rho) == (2, 1e-3)
    assert demo_preset.trajectory.pieces == 3, "the original is untouched"
    assert p.vehicle == demo_preset.vehicle


@pytest.mark.parametrize(
    "changes, key",
    [
        ({"trajectory": {"pieces": 0}}, "trajectory.pieces"),
        ({"trajectory": {"pices": 2}}, "trajectory.pices"),
        ({"planning": {"rho": 0.2}}, "planning.rho"),
        ({"planning": {"optimizer": "lbfgs"}}, "planning.optimizer"),
        ({"integrator": {"dt_s": 0.035}}, "integrator.dt_s"),
        ({"trajectory": {"pieces": 7}}, "integrator.dt_s"),  # 300 RK4 steps are not a multiple of 7 pieces
        ({"vehicles": {"mass_kg": 1.0}}, "vehicles"),
        ({"name": {"x": 1}}, "name"),
    ],
)
def test_with_changes_validates(demo_preset, changes, key):
    with pytest.raises(PresetError) as info:
        demo_preset.with_changes(**changes)
    assert key in str(info.value)


# ------------------------------------------------------------------------------------------ model version
def test_every_result_constant_resolves_to_a_number():
    from cop_app import config

    values = config.result_constants()
    assert set(values) == set(config.RESULT_CONSTANTS) and len(config.RESULT_CONSTANTS) >= 12
    for name, value in values.items():
        flat = np.ravel(np.asarray(value, float))  # numbers or tuples of numbers, nothing else
        assert flat.size >= 1 and np.all(np.isfinite(flat)), name


def test_a_changed_result_constant_changes_the_model_version_and_every_result_key(demo_preset, monkeypatch):
    from cop_app import config
    from cop_app.evaluation import campaign
    from cop_app.planning import optimize

    config.model_version.cache_clear()
    before = (config.model_version(), demo_preset.problem_key(), campaign.evaluation_key(demo_preset))
    assert before[0].startswith(config.MODEL_VERSION + "+")
    assert config.model_version() == before[0], "deterministic"
    monkeypatch.setattr(optimize, "SOLVER_BACKOFF", (3e-3, 0.9))
    config.model_version.cache_clear()
    try:
        after = (config.model_version(), demo_preset.problem_key(), campaign.evaluation_key(demo_preset))
        assert all(a != b for a, b in zip(after, before, strict=True)), (before, after)
    finally:
        monkeypatch.undo()
        config.model_version.cache_clear()
    assert (config.model_version(), demo_preset.problem_key()) == before[:2]


def test_a_result_constant_that_does_not_resolve_is_named(monkeypatch):
    from cop_app import config

    monkeypatch.setattr(config, "RESULT_CONSTANTS", ("cop_app.planning.optimize.NO_SUCH_CONSTANT",))
    with pytest.raises(PresetError, match="NO_SUCH_CONSTANT"):
        config.result_constants()
