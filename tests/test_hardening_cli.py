"""The issue's battery of careless and hostile command lines: each ends in exit status 2 and one line
``error: ...`` naming the option, before any planning, and a path that is not a store is never
touched (the folder around it is compared byte for byte before and after).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from cop_app import cli
from cop_app.config import MAX_CAMPAIGN_TARGETS, PresetError, load_preset
from cop_app.planning import pipeline

REPO = Path(__file__).resolve().parent.parent


def _snapshot(folder: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


@pytest.fixture
def place(tmp_path, monkeypatch):
    """A working folder with a text file, a folder, a plain file, presets good and bad; cwd is it."""
    (tmp_path / "notes.txt").write_text("my notes\n" * 50)
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "keep.txt").write_text("keep")
    (tmp_path / "afile").write_text("x")
    (tmp_path / "binary.toml").write_bytes(b"\x00\x01\xff\xfe binary")
    (tmp_path / "empty.toml").write_text("# nothing\n")
    (tmp_path / "deep.toml").write_text("x = " + "[" * 3000 + "]" * 3000 + "\n")
    (tmp_path / "bigint.toml").write_text("[trajectory]\npieces = " + "9" * 400 + "\n")
    (tmp_path / "huge.toml").write_text("[trajectory]\nduration_s = 600.0\n[integrator]\ndt_s = 0.0001\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COP_STUDIO_STORE", str(tmp_path / "default-store.sqlite"))

    def no_planning(*args, **kwargs):
        raise AssertionError("the command started planning before rejecting its arguments")

    monkeypatch.setattr(pipeline, "plan", no_planning)
    return tmp_path


# (argv, fragment of the one error line); {tmp} is the working folder
BATTERY = {
    # 1. a wrong store path
    "store is a folder": (["plan", "--store", "folder"], "folder: is a folder"),
    "store is a text file": (["plan", "--store", "notes.txt"], "not a COP Studio store"),
    "store below a file": (["plan", "--store", "afile/results.sqlite"], "is a file"),
    "store folder, refused rho": (["plan", "--store", "folder", "--rho", "0"], "--rho"),
    "store text file, bad kind": (["export", "--store", "notes.txt", "--kind", "bogus"], "--kind"),
    "env store is a folder": (["plan", "--store", "{tmp}/folder"], "is a folder"),
    # 3. unbounded work
    "T 600 s at dt 1e-4": (["plan", "--no-store", "--preset", "huge.toml"], "work budget"),
    "campaign targets 1e9": (["campaign", "--no-store", "--targets", "1000000000"], "--targets"),
    "campaign targets 1e7": (["campaign", "--no-store", "--targets", "10000000"], "--targets"),
    "campaign targets 0": (["campaign", "--no-store", "--targets", "0"], "--targets"),
    # 5. former tracebacks
    "export into a missing folder": (["export", "--no-store", "--out", "missing/x.csv"], "does not exist"),
    "export onto a folder": (["export", "--no-store", "--out", "folder"], "is a folder"),
    "export below a file": (["export", "--no-store", "--out", "afile/x.csv"], "is a file"),
    "export into an unwritable folder": (["export", "--no-store", "--out", "/proc/cop.csv"], "cannot write"),
    "export onto /dev/full": (["export", "--no-store", "--out", "/dev/full"], "not a regular file"),
    "point id of 20 digits": (["export", "--kind", "point-12345678901234567890"], "--kind"),
    "400-digit integer in a preset": (["plan", "--no-store", "--preset", "bigint.toml"], "trajectory.pieces"),
    "deeply nested TOML": (["plan", "--no-store", "--preset", "deep.toml"], "nested too deeply"),
    "campaign out at a file": (["campaign", "--no-store", "--out", "afile"], "--out"),
    "campaign targets 1e9 text": (["campaign", "--no-store", "--targets", "1e9"], "--targets"),
    # 8. minor
    "argparse error": (["plan", "--workers", "two"], "--workers"),
    "unknown option": (["plan", "--bogus"], "--bogus"),
    "empty preset file": (["plan", "--no-store", "--preset", "empty.toml"], "empty.toml"),
    "binary preset file": (["plan", "--no-store", "--preset", "binary.toml"], "binary.toml"),
    "1e308 weights": (["plan", "--no-store", "--weights", "1e308", "1e308", "1"], "--weights"),
    "negative seed": (["plan", "--no-store", "--seed", "-1"], "--seed"),
    "huge seed": (["plan", "--no-store", "--seed", str(2**40)], "--seed"),
    "no workers": (["plan", "--no-store", "--workers", "0"], "--workers"),
    "NaN target": (["plan", "--no-store", "--target", "nan", "0", "0"], "--target"),
}


@pytest.mark.parametrize("case", sorted(BATTERY))
def test_battery_one_line_exit_2_nothing_touched(case, place, capsys):
    argv, fragment = BATTERY[case]
    argv = [a.replace("{tmp}", str(place)) for a in argv]
    before = _snapshot(place)
    with _no_warnings():
        try:
            code = cli.main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"{case}: expected one error line, got {lines}"
    assert lines[0].startswith("error: ") and "Traceback" not in err, lines[0]
    assert fragment in lines[0], f"{case}: {fragment!r} missing from {lines[0]!r}"
    assert code == 2, (case, code)
    assert _snapshot(place) == before, f"{case}: a refused command changed or created files"


class _no_warnings:  # noqa: N801 - a context manager used like a function
    """Fail on any warning (the 1e308 weights used to print a NumPy overflow warning first)."""

    def __enter__(self):
        import warnings

        self._catch = warnings.catch_warnings()
        self._catch.__enter__()
        warnings.simplefilter("error")

    def __exit__(self, *exc):
        self._catch.__exit__(*exc)


def test_battery_count():
    """The number of tries in the battery (quoted in the README and the report)."""
    assert len(BATTERY) == 29


def test_over_budget_presets_are_refused_before_any_allocation(tmp_path):
    path = tmp_path / "huge.toml"
    path.write_text("[trajectory]\nduration_s = 600.0\n[integrator]\ndt_s = 0.0001\n")
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(PresetError, match=r"work budget: T/dt .* 6000000 steps per flight exceeds 20000"):
        load_preset(path)
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert elapsed < 0.5 and peak < 2_000_000, (elapsed, peak)
    demo = load_preset("demo")
    for changes, fragment in [
        ({"evaluation": {"flights": 10000, "levels": [0.01, 0.02, 0.05, 0.1]}}, "Monte-Carlo"),
        ({"estimation": {"runs": 1000, "rate_hz": 1000.0}}, "EKF steps"),
        ({"planning": {"max_evals": 100000}, "trajectory": {"duration_s": 200.0}}, "per plan"),
    ]:
        with pytest.raises(PresetError, match=fragment):
            demo.with_changes(**changes)
    for name in ("demo", "paper", "aggressive"):  # the shipped presets are well inside
        load_preset(name)


def test_campaign_entry_validates_its_arguments_before_running(tmp_path, capsys):
    from cop_app.evaluation import campaign

    (tmp_path / "file").write_text("x")
    for argv, fragment in [
        (["--targets", str(MAX_CAMPAIGN_TARGETS + 1)], "--targets"),
        (["--out", str(tmp_path / "file")], "--out"),
    ]:
        code = campaign.main(argv)
        err = capsys.readouterr().err
        assert code == 2 and fragment in err and len(err.strip().splitlines()) == 1, err


def test_subprocess_battery_has_no_traceback(tmp_path):
    """A few of the battery as real processes (the in-process runs could hide stderr noise)."""
    (tmp_path / "notes.txt").write_text("notes")
    env = {**os.environ, "COP_STUDIO_STORE": str(tmp_path / "folder"), "PYTHONPATH": str(REPO)}
    (tmp_path / "folder").mkdir()
    before = _snapshot(tmp_path)
    for argv, fragment in [
        (["plan", "--rho", "0"], "--rho"),  # the env store is a folder: untouched, argument refused first
        (["plan"], "is a folder"),
        (["export", "--out", "missing/x.csv"], "does not exist"),
        (["campaign", "--targets", "1e9"], "--targets"),
    ]:
        proc = subprocess.run(
            [sys.executable, "-m", "cop_app.cli", *argv], capture_output=True, text=True, cwd=tmp_path, env=env
        )
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 2 and len(lines) == 1 and fragment in lines[0], (argv, proc.stderr)
    assert _snapshot(tmp_path) == before


def test_store_check_repair_export_commands(tmp_path, capsys):
    import sqlite3

    import numpy as np

    from cop_app.io.store import ResultStore

    path = tmp_path / "s.sqlite"
    with ResultStore(path) as s:
        for i in range(3):
            s.put_stage("K", f"s{i}", {"x": np.arange(i + 1)})
    assert cli.main(["store", "check", str(path)]) == 0
    assert "ok" in capsys.readouterr().out
    with sqlite3.connect(path) as raw:
        raw.execute("UPDATE stages SET doc = 'broken' WHERE stage = 's1'")
    raw.close()
    assert cli.main(["store", "check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "DAMAGED" in out and "'s1'" in out
    assert cli.main(["store", "export", str(path), "--out", str(tmp_path / "dump.json")]) == 0
    assert (tmp_path / "dump.json").is_file()
    capsys.readouterr()
    assert cli.main(["store", "repair", str(path)]) == 0
    assert "corrupt-" in capsys.readouterr().out
    assert cli.main(["store", "check", str(path)]) == 0
    with ResultStore(path) as s:
        assert s.list_stages("K") == ["s0", "s2"]
    (tmp_path / "notes.txt").write_text("notes")
    assert cli.main(["store", "repair", str(tmp_path / "notes.txt")]) == 2
    assert (tmp_path / "notes.txt").read_text() == "notes"


def test_truncated_ekf_library_is_rebuilt_not_loaded(tmp_path, monkeypatch):
    """A truncated compiled EKF in the cache used to kill the process with SIGBUS."""
    script = (
        "import numpy as np\n"
        "from cop_app.estimation.functions import ekf_functions\n"
        "from cop_app.config import load_preset\n"
        "p = load_preset('demo')\n"
        "print(ekf_functions(p.vehicle, p.integrator.dt_s, 1, (p.vehicle.kf, p.vehicle.km), True)[2])\n"
    )
    env = {**os.environ, "COP_STUDIO_CACHE": str(tmp_path), "PYTHONPATH": str(REPO)}
    first = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert first.returncode == 0 and first.stdout.strip() == "compiled-built", first.stderr
    libs = sorted(tmp_path.glob("cop_ekf*_ekf_step.so"))
    assert len(libs) == 1 and libs[0].with_suffix(".sha256").is_file()
    again = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert again.stdout.strip() == "compiled-cached", again.stderr
    data = libs[0].read_bytes()
    libs[0].write_bytes(data[: len(data) // 3])  # truncated, as by a full disk or a killed copy
    third = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert third.returncode == 0 and third.stdout.strip() == "compiled-built", (third.returncode, third.stderr)
    assert libs[0].read_bytes() != data[: len(data) // 3]


@pytest.mark.slow  # a demo plan and two points: about 30 s on 2 busy cores
def test_dashboard_worker_answers_an_identical_point_from_the_stored_points(tmp_path):
    """The dashboard's point job (``workers.run_point``) reuses a stored identical point: no second row."""
    import numpy as np

    from cop_app.app import workers
    from cop_app.io.store import ResultStore

    problem = pipeline.problem_for(load_preset("demo"))
    with ResultStore(tmp_path / "s.sqlite") as store:
        plan = pipeline.plan(problem, store=store)
        stages = {n: s.to_payload() for n, s in plan.stages.items()}
        kw = {"cancel": lambda: False, "emit": lambda message: None}
        first = workers.run_point(problem.to_dict(), stages, [], (0.2, 0.3, 0.5), 1e-3, **kw)
        assert first["point_id"] is None and first["status"] not in ("error", "cancelled")
        point_id = store.add_point(plan.problem_key, first["stage"])  # what the controller does
        stored = store.list_points(plan.problem_key)
        again = workers.run_point(problem.to_dict(), stages, stored, (0.2, 0.3, 0.5), 1e-3, **kw)
        assert again["point_id"] == point_id
        np.testing.assert_array_equal(again["stage"]["result"]["z"], first["stage"]["result"]["z"])
        other = workers.run_point(problem.to_dict(), stages, stored, (0.2, 0.3, 0.5), 2e-3, **kw)
        assert other["point_id"] is None  # another rho is another point
