"""``cop-app export`` with the export options: files written, sidecar, feasibility report, one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cop_app import cli
from cop_app.io import export
from cop_app.planning import pipeline


def _run(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_export_with_offset_timescale_and_scalar_last_writes_csv_sidecar_and_report(capsys, tmp_path):
    out = tmp_path / "flight.csv"
    store = str(tmp_path / "store.sqlite")
    common = ["export", "--preset", "demo", "--store", store, "--kind", "sis"]
    code, text, err = _run(
        capsys,
        *common,
        "--offset",
        "0",
        "0",
        "1",
        "--timescale",
        "2",
        "--quaternion",
        "xyzw",
        "--rate",
        "20",
        "--out",
        str(out),
    )
    assert code == 0, err
    assert f"wrote {out}" in text and f"wrote {out}.json" in text
    assert "feasibility for hummingbird (timescale 2, offset 0, 0, 1 m)" in text
    for name in ("speed_max_m_s", "tilt_max_deg", "body_rate_xy_max_rad_s", "thrust_max_n", "z_min_m"):
        assert name in text
    data = export.read_sampled_csv(out.read_text())
    meta = json.loads((tmp_path / "flight.csv.json").read_text())
    assert meta["timescale"] == 2.0 and meta["offset_m"] == [0.0, 0.0, 1.0]
    assert meta["duration_s"] == pytest.approx(12.0) and data["t_s"][-1] == pytest.approx(12.0)
    assert out.read_text().splitlines()[0].split(",")[-17:-13] == ["x_m", "y_m", "z_m", "qx"]
    np.testing.assert_allclose(data["z_d_m"][0], 1.0, atol=1e-12)  # planned start z = 0, offset 1 m
    assert meta["feasibility"]["status"] in text.lower()

    # the polynomial file of the same plan (answered from the store) and the same report's numbers
    poly = tmp_path / "flight_poly.csv"
    code, text2, err = _run(
        capsys, *common, "--format", "poly", "--offset", "0", "0", "1", "--timescale", "2", "--out", str(poly)
    )
    assert code == 0, err
    rows = export.read_polynomial_csv(poly.read_text())
    assert sum(d for d, _ in rows) == pytest.approx(12.0)
    t = data["t_s"]
    np.testing.assert_allclose(export.evaluate_polynomial_csv(rows, t)[:, 2], data["z_d_m"], atol=1e-9)
    assert json.loads((tmp_path / "flight_poly.csv.json").read_text())["timescale"] == 2.0


@pytest.mark.parametrize(
    "extra, fragments",
    [
        (["--timescale", "0"], ["--timescale", "[0.1, 10]"]),
        (["--offset", "1", "2", "3", "--start-at", "0", "0", "1"], ["--offset and --start-at"]),
        (["--format", "poly", "--yaw", "wrapped"], ["--yaw", "csv only"]),
    ],
    ids=["bad timescale", "offset and start-at", "wrapped polynomial"],
)
def test_bad_export_options_fail_before_planning(extra, fragments, capsys, monkeypatch, tmp_path):
    def no_planning(*args, **kwargs):
        raise AssertionError("planned before rejecting the options")

    monkeypatch.setattr(pipeline, "plan", no_planning)
    code, out, err = _run(capsys, "export", "--preset", "demo", "--no-store", *extra)
    line = err.strip().splitlines()[-1]
    assert code == 2 and line.startswith("error: "), err
    for fragment in fragments:
        assert fragment in line, line


def test_an_infeasible_result_is_not_exported_as_a_plan(capsys, monkeypatch):
    from types import SimpleNamespace

    bad = SimpleNamespace(ok=False, status="infeasible", message="speed_max_m_s: 2.1 m/s > 1.5 m/s")
    stage = SimpleNamespace(result=bad, accepted=True, z=np.zeros(3))
    monkeypatch.setattr(pipeline, "plan", lambda *a, **k: SimpleNamespace(stages={"cop": stage}))
    code, out, err = _run(capsys, "export", "--preset", "demo", "--no-store", "--kind", "cop")
    line = err.strip().splitlines()[-1]
    assert code == 2 and "infeasible" in line and "speed_max_m_s" in line and "--force" in line
    assert "wrote" not in out
