"""Tests of the command line (:mod:`cop_app.cli`), in-process through ``main([...])`` and once per
kind of call as a real ``python -m cop_app.cli`` subprocess.

Every expected failure must end in exit status 2 and exactly one stderr line ``error: ...`` that
names the offending field; no traceback. The plan runs once for this module (demo preset, a fresh
store); the repeated plan and the exports are answered from that store.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cop_app import cli
from cop_app.config import load_preset
from cop_app.io import export
from cop_app.planning import pipeline

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _no_user_store(tmp_path, monkeypatch):
    """Never touch the user's data directory, even if a test forgets --store."""
    monkeypatch.setenv("COP_STUDIO_STORE", str(tmp_path / "default-store.sqlite"))


@pytest.fixture(scope="module")
def cli_store(tmp_path_factory):
    return tmp_path_factory.mktemp("cli-store") / "results.sqlite"


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one error line, got {lines}"
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in err
    return lines[0]


# ------------------------------------------------------------------------------------------ expected errors
ERRORS = {
    "negative weight": (
        ["plan", "--preset", "demo", "--no-store", "--weights", "-0.1", "0.6", "0.5"],
        ["--weights", "[0, 1]"],
    ),
    "weights off the simplex": (
        ["plan", "--preset", "demo", "--no-store", "--weights", "0.5", "0.5", "0.5"],
        ["--weights", "sum to 1"],
    ),
    "rho out of range": (
        ["plan", "--preset", "demo", "--no-store", "--rho", "0.5"],
        ["--rho", "[0.0001, 0.01]"],
    ),
    "rho out of range with weights": (
        ["plan", "--preset", "demo", "--no-store", "--weights", "0.5", "0.5", "0", "--rho", "1e-5"],
        ["--rho", "[0.0001, 0.01]"],
    ),
    "target outside the box": (
        ["plan", "--preset", "demo", "--no-store", "--target", "9", "0", "0"],
        ["target", "x = 9", "[-1, 3]"],
    ),
    "target with 2 numbers": (
        ["plan", "--preset", "demo", "--no-store", "--target", "1", "1"],
        ["--target", "X Y Z"],
    ),
    "unknown preset": (
        ["plan", "--preset", "no-such-preset", "--no-store"],
        ["preset", "no-such-preset", "demo", "paper", "aggressive"],
    ),
    "unknown export kind": (
        ["export", "--preset", "demo", "--no-store", "--kind", "bogus"],
        ["--kind", "'bogus'", "cop"],
    ),
    "point kind without a store": (
        ["export", "--preset", "demo", "--no-store", "--kind", "point-3"],
        ["--kind", "store"],
    ),
}


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_expected_errors_exit_2_with_one_line_naming_the_field(case, capsys, monkeypatch):
    argv, fragments = ERRORS[case]

    def no_planning(*args, **kwargs):  # validation comes before any optimisation
        raise AssertionError(f"{case}: the CLI started planning before rejecting its arguments")

    monkeypatch.setattr(pipeline, "plan", no_planning)
    code, out, err = _run(capsys, *argv)
    line = _error_line(err)
    assert code == 2, (code, line)
    for fragment in fragments:
        assert fragment in line, f"{case}: {fragment!r} missing from {line!r}"


@pytest.mark.parametrize(
    "extra, fragments",
    [
        (["--format", "xml"], ["format", "'xml'", "'csv', 'poly'"]),
        (["--rate", "5000"], ["rate", "[1, 1000]"]),
    ],
    ids=["bad format", "bad rate"],
)
def test_bad_export_options_fail_before_planning(extra, fragments, capsys, monkeypatch, tmp_path):
    """A typo in --format or --rate must not cost a whole plan first (minutes on the paper preset)."""

    def no_planning(*args, **kwargs):
        raise AssertionError("the CLI planned before rejecting --format/--rate")

    monkeypatch.setattr(pipeline, "plan", no_planning)
    code, out, err = _run(capsys, "export", "--preset", "demo", "--store", str(tmp_path / "s.sqlite"), *extra)
    line = _error_line(err)
    assert code == 2
    for fragment in fragments:
        assert fragment in line, line


def test_a_malformed_preset_file_is_a_one_line_error(capsys, tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("[trajectory]\npieces = 0\n")
    code, out, err = _run(capsys, "plan", "--preset", str(path), "--no-store")
    line = _error_line(err)
    assert code == 2 and "trajectory.pieces" in line and "[1, 20]" in line


def test_subprocess_errors_have_no_traceback(tmp_path):
    env = {**os.environ, "COP_STUDIO_STORE": str(tmp_path / "s.sqlite"), "PYTHONPATH": str(REPO)}
    for argv, fragment in [
        (["plan", "--preset", "demo", "--no-store", "--weights", "-0.1", "0.6", "0.5"], "--weights"),
        (["plan", "--preset", "no-such-preset"], "no-such-preset"),
        (["export", "--preset", "demo", "--no-store", "--kind", "bogus"], "--kind"),
    ]:
        proc = subprocess.run(
            [sys.executable, "-m", "cop_app.cli", *argv],
            capture_output=True,
            text=True,
            cwd=tmp_path,
            env=env,
            timeout=120,
        )
        assert proc.returncode == 2, (argv, proc.returncode, proc.stderr)
        assert "Traceback" not in proc.stderr, proc.stderr
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], proc.stderr


def test_subprocess_presets_lists_the_shipped_presets(tmp_path):
    env = {**os.environ, "COP_STUDIO_STORE": str(tmp_path / "s.sqlite"), "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "cop_app.cli", "presets"], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    names = [line.split()[0] for line in proc.stdout.splitlines() if line.strip()]
    assert {"paper", "demo", "aggressive"} <= set(names)


def test_presets_lists_paper_demo_aggressive_with_descriptions(capsys):
    code, out, err = _run(capsys, "presets")
    assert code == 0 and err == ""
    rows = {line.split()[0]: line for line in out.splitlines() if line.strip()}
    for name in ("paper", "demo", "aggressive"):
        assert name in rows
        assert load_preset(name).description in rows[name]


# ---------------------------------------------------------------------------------------- plan and export
def _table_rows(out: str) -> dict[str, list[str]]:
    return {line.split()[0]: line.split() for line in out.splitlines() if line.strip()}


@pytest.fixture(scope="module")
def first_plan(cli_store):
    """``plan --preset demo --store TMP`` once for the module: (exit code, stdout)."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = cli.main(["plan", "--preset", "demo", "--store", str(cli_store)])
    return code, out.getvalue(), err.getvalue()


def test_plan_prints_every_stage(first_plan):
    code, out, err = first_plan
    assert code == 0, out + err
    assert "Traceback" not in err and "error" not in err
    rows = _table_rows(out)
    assert rows["stage"][:5] == ["stage", "status", "F_Pi", "F_Theta", "F_E2LOG"]
    for stage in pipeline.STAGES:
        assert stage in rows, f"stage {stage} missing from the table:\n{out}"
        F = [float(v) for v in rows[stage][2:5]] if rows[stage][2] != "(rejected)" else None
        if F is None:  # "max_evals (rejected)" shifts the columns by one
            F = [float(v) for v in rows[stage][3:6]]
        assert all(np.isfinite(F))
    assert "utopia F^O" in out and "nadir  F^N" in out and "COP posterior filter" in out
    assert "answered from the store" not in out


def test_second_identical_plan_is_answered_from_the_store(first_plan, cli_store, capsys):
    code, out, err = _run(capsys, "plan", "--preset", "demo", "--store", str(cli_store))
    assert code == 0
    line = next(line for line in out.splitlines() if line.startswith("answered from the store"))
    assert [s.strip() for s in line.split(":", 1)[1].split(",")] == list(pipeline.STAGES)
    # the same numbers as the first call
    first, again = _table_rows(first_plan[1]), _table_rows(out)
    for stage in pipeline.STAGES:
        assert again[stage][:-1] == first[stage][:-1], stage  # all but the wall time column


def test_export_csv_and_poly_parse_and_describe_the_same_curve(first_plan, cli_store, capsys, tmp_path):
    csv_path, poly_path = tmp_path / "cop.csv", tmp_path / "cop_poly.csv"
    common = ["export", "--preset", "demo", "--store", str(cli_store), "--kind", "cop"]
    code, out, err = _run(capsys, *common, "--format", "csv", "--rate", "50", "--out", str(csv_path))
    assert code == 0, err
    assert f"wrote {csv_path}" in out
    code, out, err = _run(capsys, *common, "--format", "poly", "--out", str(poly_path))
    assert code == 0, err

    demo = load_preset("demo")
    sampled = export.read_sampled_csv(csv_path.read_text())
    assert set(export.SAMPLED_COLUMNS) <= set(sampled)
    t = sampled["t_s"]
    assert t.size == int(demo.trajectory.duration_s * 50) + 1
    np.testing.assert_allclose(t, np.arange(t.size) / 50.0, rtol=0, atol=1e-12)
    sidecar = json.loads(Path(f"{csv_path}.json").read_text())  # the metadata: beside the plain CSV
    assert sidecar["problem_key"] == pipeline.problem_for(demo).problem_key()

    pieces = export.read_polynomial_csv(poly_path.read_text())
    assert len(pieces) == demo.trajectory.pieces
    assert sum(d for d, _ in pieces) == pytest.approx(demo.trajectory.duration_s, rel=1e-12)
    # the two files of the same trajectory agree: polynomial reference = sampled reference columns
    ref = export.evaluate_polynomial_csv(pieces, t)
    sampled_ref = np.column_stack([sampled[c] for c in ("x_d_m", "y_d_m", "z_d_m", "yaw_d_rad")])
    np.testing.assert_allclose(ref, sampled_ref, atol=1e-9)
    # starts at the preset's start, ends on the target way-point moved by the end offset (< end_offset_bound)
    np.testing.assert_allclose(ref[0], demo.trajectory.start, atol=1e-12)
    offset = ref[-1, :3] - np.asarray(demo.trajectory.target[:3])
    assert np.all(np.abs(offset) <= demo.trajectory.end_offset_bound_m + 1e-12)
    assert ref[-1, 3] == pytest.approx(demo.trajectory.target[3], abs=1e-12)
    # and the nominal flight in the csv ends on the target
    end = np.array([sampled[c][-1] for c in ("x_m", "y_m", "z_m")])
    assert np.linalg.norm(end - np.asarray(demo.trajectory.target[:3])) <= demo.trajectory.end_tolerance_m * 1.001


def test_export_of_an_unstored_point_is_a_one_line_error(first_plan, cli_store, capsys):
    code, out, err = _run(capsys, "export", "--preset", "demo", "--store", str(cli_store), "--kind", "point-999999")
    line = _error_line(err)
    assert code == 2 and "--kind" in line and "999999" in line


def test_bench_quick_writes_json_with_the_core_figures_and_their_spread(capsys, tmp_path):
    """``cop-app bench --quick --json`` on the demo: every core row has a median inside its p10-p90
    band, and the compiled flight beats the SciPy flight it is compared with in the same run."""
    import json

    out_json = tmp_path / "bench.json"
    code, out, _ = _run(capsys, "bench", "--preset", "demo", "--quick", "--json", str(out_json))
    assert code == 0
    rows = {r["name"]: r for r in json.loads(out_json.read_text())["results"]}
    core = [r for r in rows.values() if "spread" in r]
    assert len(core) == 5
    for r in core:
        sp = r["spread"]
        assert sp["p10"] <= r["seconds"] <= sp["p90"] and sp["repeats"] >= 30, r
    speedup = next(r for n, r in rows.items() if n.startswith("speed-up"))
    assert speedup["ratio"] > 1.0
    assert "F_Pi, F_Theta and their exact gradients" in out


def test_an_identical_point_is_answered_from_the_store(first_plan, cli_store, capsys):
    """``plan --weights 0.2 0.3 0.5`` twice stores one point; the second call optimises nothing."""
    from cop_app.io.store import ResultStore

    argv = ["plan", "--preset", "demo", "--store", str(cli_store), "--weights", "0.2", "0.3", "0.5"]
    code, out, err = _run(capsys, *argv)
    assert code in (0, 1), err
    key = pipeline.problem_for(load_preset("demo")).problem_key()
    with ResultStore(cli_store) as s:
        points = [p for p in s.list_points(key) if p["weights"] == [0.2, 0.3, 0.5]]
    assert len(points) == 1
    first_row = _table_rows(out)[f"point-{points[0]['id']}"]

    def no_optimisation(*args, **kwargs):
        raise AssertionError("an identical point was optimised again")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "run_stage", no_optimisation)
        code, again, err = _run(capsys, *argv)
    assert code in (0, 1), err
    line = next(line for line in again.splitlines() if line.startswith("answered from the store"))
    assert f"point-{points[0]['id']}" in line
    assert _table_rows(again)[f"point-{points[0]['id']}"][:-1] == first_row[:-1]
    with ResultStore(cli_store) as s:
        assert len([p for p in s.list_points(key) if p["weights"] == [0.2, 0.3, 0.5]]) == 1


# ------------------------------------------------------------------------------------------ errors vs. bugs
def test_an_internal_value_error_is_a_traceback_not_an_input_error(monkeypatch, capsys):
    """Only what the user gave (InputError: PresetError, CliError, ...) becomes ``error:`` with exit 2;
    a ValueError from inside the code is a bug and propagates with its traceback."""
    import cop_app.cli as cli_module

    def broken(args):
        raise ValueError("an internal invariant broke")

    monkeypatch.setattr(cli_module.housekeeping, "cmd_presets", broken)  # the parser binds it there
    with pytest.raises(ValueError, match="internal invariant"):
        cli_module.main(["presets"])
    assert "error:" not in capsys.readouterr().err


def test_an_input_error_is_one_line_and_with_verbose_also_its_traceback(capsys):
    import cop_app.cli as cli_module

    assert cli_module.main(["plan", "--rho", "0", "--no-store"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "--rho" in err and len(err.strip().splitlines()) == 1, err
    assert cli_module.main(["-v", "plan", "--rho", "0", "--no-store"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.strip().splitlines()[-1].startswith("error:"), err


def test_the_campaign_command_keeps_bugs_and_input_errors_apart(monkeypatch, tmp_path, capsys):
    from cop_app.evaluation import campaign

    def broken(*args, **kwargs):
        raise ValueError("an internal invariant broke")

    monkeypatch.setattr(campaign.cli, "run_campaign_cli", broken)
    with pytest.raises(ValueError, match="internal invariant"):
        campaign.main(["--targets", "1", "--out", str(tmp_path / "out")])
    assert campaign.main(["-v", "--targets", "0"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("error: --targets"), err
