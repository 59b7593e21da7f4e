"""Tests of ``cop_app.io.export``: the files are checked against independent oracles, not against themselves.

* The sampled CSV is read back, its reference re-built by quintic Hermite interpolation of the exported samples
  and derivatives (``scipy.interpolate.BPoly.from_derivatives``) and flown with SciPy's DOP853 through the NumPy
  closed loop of :mod:`cop_app.benchmark.reference`; the exported flight columns must match that flight.
* At the RK4 rate the exported rows must be the stored nominal flight of the compiled core.
* The polynomial CSV, evaluated by its own Horner reader, must be the Bézier curve.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json

import numpy as np
import pytest
from scipy.interpolate import BPoly

from cop_app.benchmark import reference
from cop_app.core.bezier import POLY_CSV_HEADER, random_waypoints
from cop_app.core.flight import FlightStructure
from cop_app.io import export

EXPECTED_COLUMNS = (
    "t_s, x_d_m, y_d_m, z_d_m, yaw_d_rad, vx_d_m_s, vy_d_m_s, vz_d_m_s, yaw_rate_d_rad_s, ax_d_m_s2, ay_d_m_s2, "
    "az_d_m_s2, yaw_acc_d_rad_s2, jx_d_m_s3, jy_d_m_s3, jz_d_m_s3, qw_d, qx_d, qy_d, qz_d, wx_d_rad_s, wy_d_rad_s, "
    "wz_d_rad_s, thrust_d_n, x_m, y_m, z_m, qw, qx, qy, qz, vx_m_s, vy_m_s, "
    "vz_m_s, wx_rad_s, wy_rad_s, wz_rad_s, rotor1_rev_s, rotor2_rev_s, rotor3_rev_s, rotor4_rev_s"
).split(", ")
"""The documented column list plus the flatness columns, written out independently of the module's constant."""

POSITION = ("x_m", "y_m", "z_m")
VELOCITY = ("vx_m_s", "vy_m_s", "vz_m_s")
QUATERNION = ("qw", "qx", "qy", "qz")
RATES = ("wx_rad_s", "wy_rad_s", "wz_rad_s")
ROTORS = ("rotor1_rev_s", "rotor2_rev_s", "rotor3_rev_s", "rotor4_rev_s")
FLAT_DERIVATIVES = (  # per flat output: value, first and second time derivative columns
    ("x_d_m", "vx_d_m_s", "ax_d_m_s2"),
    ("y_d_m", "vy_d_m_s", "ay_d_m_s2"),
    ("z_d_m", "vz_d_m_s", "az_d_m_s2"),
    ("yaw_d_rad", "yaw_rate_d_rad_s", "yaw_acc_d_rad_s2"),
)
JERK = ("jx_d_m_s3", "jy_d_m_s3", "jz_d_m_s3")


def columns(data: dict, names) -> np.ndarray:
    """(M, len(names)) stack of read-back columns."""
    return np.column_stack([data[n] for n in names])


@pytest.fixture(scope="module")
def problem(demo_preset):
    """A seeded random trajectory of the demo preset with a non-trivial start and end offset."""
    structure = FlightStructure(demo_preset)
    low, high = demo_preset.trajectory.box()
    a = random_waypoints(structure.layout, low, high, np.random.default_rng(3))
    z = np.concatenate([a, [0.05, -0.03, 0.02]])
    start = np.array([0.3, -0.2, 0.1, 0.2])
    target = demo_preset.trajectory.resolved_target()
    return demo_preset, z, start, target


class HermiteReference:
    """The exported reference re-built by quintic Hermite interpolation (value, rate, acceleration per sample).

    Exact for the quintic Bézier pieces when every sample interval lies inside one piece (the demo's knots at
    0, 2, 4, 6 s are on the 200 Hz grid). Duck-types ``PiecewiseBezier.evaluate`` for ``reference.closed_loop_rhs``.
    """

    def __init__(self, data: dict):
        t = data["t_s"]
        self.splines = [BPoly.from_derivatives(t, columns(data, names)) for names in FLAT_DERIVATIVES]
        self.derivatives = [[sp.derivative(k) if k else sp for k in range(4)] for sp in self.splines]

    def evaluate(self, t, order: int = 0) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.column_stack([d[order](t) for d in self.derivatives])


# ------------------------------------------------------------------------------------------- sampled CSV
def test_sampled_csv_read_back_and_flown_reproduces_the_stored_flight(problem, demo_flight):
    preset, z, start, target = problem
    rate = 200.0
    data = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=rate))
    t = data["t_s"]
    np.testing.assert_allclose(t, np.arange(t.size) / rate, rtol=0, atol=1e-12)
    assert t[-1] == pytest.approx(preset.trajectory.duration_s)

    ref = HermiteReference(data)
    # the jerk columns are the derivative of the exported accelerations (away from the C^2 joins of the pieces)
    knots = np.linspace(0.0, preset.trajectory.duration_s, preset.trajectory.pieces + 1)[1:-1]
    off_knot = np.min(np.abs(t[:, None] - knots[None, :]), axis=1) > 1e-9
    jerk = ref.evaluate(t[off_knot], 3)[:, :3]
    np.testing.assert_allclose(columns(data, JERK)[off_knot], jerk, rtol=0, atol=1e-6)

    p_nominal = preset.vehicle.p_nominal
    sol = reference.simulate_scipy(preset, ref, p_nominal, t_eval=t, start=start, rtol=1e-9, atol=1e-11)
    assert sol.status == 0
    y = sol.y.T  # (M, 16): r, v, q, omega, integrator

    # Stated tolerances. The exported flight is RK4 at dt = 0.02 s, linearly interpolated to 200 Hz: on the RK4
    # grid the position agrees with DOP853 to a few micrometres; between RK4 samples the linear interpolation
    # adds up to ~dt^2 |a| / 8 (0.5 mm here).
    on_grid = slice(0, None, int(round(rate * preset.integrator.dt_s)))
    np.testing.assert_allclose(columns(data, POSITION)[on_grid], y[on_grid, 0:3], rtol=0, atol=2e-5)
    np.testing.assert_allclose(columns(data, POSITION), y[:, 0:3], rtol=0, atol=2e-3)
    np.testing.assert_allclose(columns(data, VELOCITY), y[:, 3:6], rtol=0, atol=1e-2)
    np.testing.assert_allclose(columns(data, QUATERNION), y[:, 6:10], rtol=0, atol=2e-3)
    np.testing.assert_allclose(columns(data, RATES), y[:, 10:13], rtol=0, atol=5e-2)
    assert np.max(np.abs(np.linalg.norm(columns(data, QUATERNION), axis=1) - 1.0)) < 1e-5

    # rotor speeds: the NumPy controller's squared speeds on the SciPy flight, in rev/s
    _, control = reference.closed_loop_rhs(preset, ref, p_nominal)
    u = np.array([control(tk, yk)[0] for tk, yk in zip(t[on_grid], y[on_grid], strict=True)])
    np.testing.assert_allclose(columns(data, ROTORS)[on_grid], np.sqrt(u), rtol=1e-3)


def test_flight_columns_are_the_nominal_flight_at_the_rk4_rate(problem, demo_flight):
    preset, z, start, target = problem
    dt = preset.integrator.dt_s
    data = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=1.0 / dt))
    nominal = demo_flight.nominal(z, start, target)
    Z, U, REF = nominal["Z"], nominal["U"], nominal["REF"]

    np.testing.assert_allclose(data["t_s"], nominal["t"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(columns(data, POSITION), Z[0:3].T, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(columns(data, VELOCITY), Z[3:6].T, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(columns(data, QUATERNION), Z[6:10].T, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(columns(data, RATES), Z[10:13].T, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(columns(data, ROTORS) ** 2, U.T, rtol=1e-12)
    # the reference columns are what the compiled controller saw (REF rows: r_d, v_d, a_d, yaw_d)
    ref_cols = ["x_d_m", "y_d_m", "z_d_m", "vx_d_m_s", "vy_d_m_s", "vz_d_m_s"]
    ref_cols += ["ax_d_m_s2", "ay_d_m_s2", "az_d_m_s2", "yaw_d_rad"]
    np.testing.assert_allclose(columns(data, ref_cols), REF.T, rtol=0, atol=1e-9)
    # the flight starts in hover at the start way-point
    np.testing.assert_allclose(columns(data, POSITION)[0], start[:3], atol=1e-15)
    np.testing.assert_allclose(data["yaw_d_rad"][0], start[3], atol=1e-15)


def test_any_rate_samples_the_curve_exactly_and_interpolates_the_flight(problem, demo_flight):
    preset, z, start, target = problem
    rate = 37.3
    data = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=rate))
    t = data["t_s"]
    T = preset.trajectory.duration_s
    assert t.size == int(np.floor(T * rate)) + 1 and t[-1] <= T
    np.testing.assert_allclose(np.diff(t), 1.0 / rate, rtol=1e-9)

    curve = FlightStructure(preset).curve(z, start, target)
    for order in range(3):
        np.testing.assert_allclose(
            columns(data, [names[order] for names in FLAT_DERIVATIVES]), curve.evaluate(t, order), atol=1e-12
        )
    np.testing.assert_allclose(columns(data, JERK), curve.evaluate(t, 3)[:, :3], atol=1e-12)

    nominal = demo_flight.nominal(z, start, target)
    for names, rows in ((POSITION, slice(0, 3)), (VELOCITY, slice(3, 6)), (RATES, slice(10, 13))):
        expected = np.column_stack([np.interp(t, nominal["t"], row) for row in nominal["Z"][rows]])
        np.testing.assert_allclose(columns(data, names), expected, rtol=0, atol=1e-12)
    # quaternion: the direction of the linear interpolation
    q_lin = np.column_stack([np.interp(t, nominal["t"], row) for row in nominal["Z"][6:10]])
    q = columns(data, QUATERNION)
    cosine = np.sum(q * q_lin, axis=1) / np.linalg.norm(q, axis=1) / np.linalg.norm(q_lin, axis=1)
    np.testing.assert_allclose(cosine, 1.0, atol=1e-12)
    u_lin = np.column_stack([np.interp(t, nominal["t"], row) for row in nominal["U"]])
    np.testing.assert_allclose(columns(data, ROTORS), np.sqrt(u_lin), rtol=1e-12)


def test_header_names_the_problem_units_and_frames(problem, demo_flight):
    preset, z, start, target = problem
    text = export.sampled_csv(
        preset, z, start, target, rate_hz=100.0, options=export.ExportOptions(metadata="comments")
    )
    lines = text.splitlines()
    n_comments = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    assert n_comments >= 8
    assert lines[n_comments].split(",") == EXPECTED_COLUMNS
    assert list(export.SAMPLED_COLUMNS) == EXPECTED_COLUMNS
    assert not any(line.startswith("#") for line in lines[n_comments + 1 :])

    data = export.read_sampled_csv(text)
    meta = data["meta"]
    assert meta["preset"] == preset.name == "demo"
    assert meta["problem_key"] == preset.problem_key()
    np.testing.assert_array_equal(json.loads(meta["target"]), target)
    np.testing.assert_array_equal(json.loads(meta["start"]), start)
    assert float(meta["duration_s"]) == preset.trajectory.duration_s
    assert float(meta["rate_hz"]) == 100.0
    assert int(meta["samples"]) == data["t_s"].size == 601
    assert "z up" in meta["frame"]
    assert "qw qx qy qz" in meta["quaternion"] and "Hamilton" in meta["quaternion"]
    assert "body->world" in meta["quaternion"]
    assert "rev/s" in meta["rotors"]
    assert set(EXPECTED_COLUMNS) <= set(data)


def test_read_sampled_csv_names_the_bad_line():
    good = "# preset: x\nt_s,x_m\n0.0,1.0\n0.1,2.0\n"
    data = export.read_sampled_csv(good)
    np.testing.assert_array_equal(data["x_m"], [1.0, 2.0])
    assert data["meta"] == {"preset": "x"}
    with pytest.raises(ValueError, match="line 5: expected 2 fields"):
        export.read_sampled_csv(good + "0.2\n")
    with pytest.raises(ValueError, match="line 4: not a number"):
        export.read_sampled_csv(good.replace("0.1,2.0", "0.1,abc"))
    with pytest.raises(ValueError, match="no column-header line"):
        export.read_sampled_csv("# only: comments\n")


# ---------------------------------------------------------------------------------------- polynomial CSV
def test_polynomial_csv_evaluates_to_the_bezier_curve(problem):
    preset, z, start, target = problem
    text = export.polynomial_csv(preset, z, start, target)
    lines = text.splitlines()
    assert lines[0] == ",".join(POLY_CSV_HEADER)
    assert lines[0].startswith("duration,x^0,x^1,") and lines[0].endswith("yaw^6,yaw^7")
    assert not any(line.startswith("#") for line in lines)
    # what Crazyswarm's uav_trajectory.py does with the file
    raw = np.loadtxt(lines, delimiter=",", skiprows=1, usecols=range(33), ndmin=2)
    assert raw.shape == (preset.trajectory.pieces, 33)

    rows = export.read_polynomial_csv(text)
    assert len(rows) == preset.trajectory.pieces
    assert sum(d for d, _ in rows) == pytest.approx(preset.trajectory.duration_s, abs=1e-12)
    assert all(c.shape == (4, 8) for _, c in rows)

    curve = FlightStructure(preset).curve(z, start, target)
    T = preset.trajectory.duration_s
    t = np.concatenate([np.random.default_rng(7).uniform(0.0, T, 500), curve.knots])
    np.testing.assert_allclose(export.evaluate_polynomial_csv(rows, t), curve.evaluate(t), rtol=0, atol=1e-9)


def test_read_polynomial_csv_accepts_a_trailing_comma_and_rejects_other_headers():
    coeffs = np.arange(32, dtype=float).reshape(4, 8) / 10.0
    row = ",".join(map(repr, [2.0, *coeffs.ravel().tolist()]))
    text = ",".join(POLY_CSV_HEADER) + ",\n" + row + ",\n"
    ((duration, read),) = export.read_polynomial_csv(text)
    assert duration == 2.0
    np.testing.assert_array_equal(read, coeffs)
    tau = 0.7
    np.testing.assert_allclose(
        export.evaluate_polynomial_csv([(duration, read)], [tau])[0], coeffs @ tau ** np.arange(8)
    )
    with pytest.raises(ValueError, match="header"):
        export.read_polynomial_csv(text.replace("duration", "time", 1))
    with pytest.raises(ValueError, match="line 2: duration must be > 0"):
        export.read_polynomial_csv(text.replace("2.0,", "0.0,", 1))


# ----------------------------------------------------------------------------------------------- entry point
def test_export_trajectory_names_files_and_returns_bytes(problem, demo_flight):
    preset, z, start, target = problem
    name, blob = export.export_trajectory(preset, z, start, target, fmt="csv", rate_hz=50.0, label="cop")
    assert name == "cop_demo_cop.csv"
    comments = export.ExportOptions(metadata="comments")
    assert blob.decode("utf-8") == export.sampled_csv(preset, z, start, target, rate_hz=50.0, options=comments)
    name, blob = export.export_trajectory(preset, z, start, target, fmt="poly", label="point 3/a")
    assert name == "cop_demo_point-3-a_poly.csv"
    assert blob.decode("utf-8") == export.polynomial_csv(preset, z, start, target)
    name, _ = export.export_trajectory(preset, z, start, target, fmt="poly")
    assert name == "cop_demo_trajectory_poly.csv"


@pytest.mark.parametrize("rate", [0.0, 0.999, 1000.5, -5.0, float("nan"), float("inf"), "100", True])
def test_bad_rate_is_refused_naming_the_field_and_range(problem, rate):
    """(``rate_hz=None`` means: the rate of the options, 100 Hz by default.)"""
    preset, z, start, target = problem
    with pytest.raises(ValueError, match=r"rate_hz.*\[1, 1000\] Hz"):
        export.ExportOptions(rate_hz=rate)
    with pytest.raises(ValueError, match=r"rate_hz.*\[1, 1000\] Hz"):
        export.sampled_csv(preset, z, start, target, rate_hz=rate)
    with pytest.raises(ValueError, match=r"rate_hz"):
        export.export_trajectory(preset, z, start, target, fmt="csv", rate_hz=rate)


def test_rate_limits_are_inclusive(problem, demo_flight):
    preset, z, start, target = problem
    for rate, samples in ((1.0, 7), (1000.0, 6001)):
        data = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=rate))
        assert data["t_s"].size == samples


@pytest.mark.parametrize("fmt", ["xlsx", "CSV", "", "polynomial"])
def test_bad_format_is_refused_naming_the_field_and_choices(problem, fmt):
    preset, z, start, target = problem
    with pytest.raises(ValueError, match=r"format.*'csv', 'poly'"):
        export.export_trajectory(preset, z, start, target, fmt=fmt)


def test_misshaped_inputs_are_refused_naming_them(problem):
    preset, z, start, target = problem
    with pytest.raises(ValueError, match="z: expected"):
        export.polynomial_csv(preset, z[:-1], start, target)
    with pytest.raises(ValueError, match="target: expected 4"):
        export.polynomial_csv(preset, z, start, target[:3])


# ------------------------------------------------------------------------------- what real software reads
def test_default_loaders_read_the_sampled_csv_and_the_sidecar_holds_the_metadata(problem, demo_flight):
    import pandas as pd

    preset, z, start, target = problem
    bundle = export.export_bundle(preset, z, start, target, fmt="csv", options=export.ExportOptions(rate_hz=50.0))
    (name, blob), (side_name, side_blob) = bundle.files.items()
    assert side_name == name + ".json"
    text = blob.decode("utf-8")
    assert not text.startswith("#")
    expected = export.read_sampled_csv(text)
    n = expected["t_s"].size

    frame = pd.read_csv(io.StringIO(text))
    assert list(frame.columns) == EXPECTED_COLUMNS and len(frame) == n
    np.testing.assert_array_equal(frame["x_m"].to_numpy(), expected["x_m"])
    structured = np.genfromtxt(io.StringIO(text), names=True, delimiter=",")
    assert structured.dtype.names == tuple(EXPECTED_COLUMNS) and structured.shape == (n,)
    np.testing.assert_array_equal(structured["qw_d"], expected["qw_d"])
    plain = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1)
    assert plain.shape == (n, len(EXPECTED_COLUMNS))
    rows = list(csv.DictReader(io.StringIO(text)))
    assert len(rows) == n and float(rows[3]["thrust_d_n"]) == expected["thrust_d_n"][3]

    meta = json.loads(side_blob)
    assert meta == json.loads(json.dumps(bundle.metadata, default=float))
    assert meta["columns"] == EXPECTED_COLUMNS
    assert meta["problem_key"] == preset.problem_key() and meta["samples"] == n
    assert meta["envelope_limits"] == {k: v for k, v in preset.envelope.active.items()}
    assert meta["feasibility"]["status"] in ("feasible", "infeasible")
    assert meta["yaw"].startswith("unwrapped") and "Hamilton" in meta["quaternion"]
    assert "lags it by up to" in meta["reference"]


def test_flatness_columns_are_the_flatness_of_the_reference(problem, demo_flight):
    from cop_app.core import flatness

    preset, z, start, target = problem
    data = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=50.0))
    curve = FlightStructure(preset).curve(z, start, target)
    v = preset.vehicle
    state = flatness.flat_state_of_curve(curve, data["t_s"], mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
    np.testing.assert_allclose(columns(data, ("qw_d", "qx_d", "qy_d", "qz_d")), state.quat_wxyz, atol=1e-15)
    np.testing.assert_allclose(columns(data, ("wx_d_rad_s", "wy_d_rad_s", "wz_d_rad_s")), state.omega_body, atol=1e-15)
    np.testing.assert_allclose(data["thrust_d_n"], state.thrust_n, rtol=1e-15)


def test_scalar_last_quaternions_permute_the_columns(problem, demo_flight):
    preset, z, start, target = problem
    first = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=20.0))
    text = export.sampled_csv(preset, z, start, target, options=export.ExportOptions(rate_hz=20.0, quaternion="xyzw"))
    last = export.read_sampled_csv(text)
    header = text.splitlines()[0].split(",")
    assert header[header.index("qx") : header.index("qx") + 4] == ["qx", "qy", "qz", "qw"]
    assert header[header.index("qx_d") : header.index("qx_d") + 4] == ["qx_d", "qy_d", "qz_d", "qw_d"]
    for name in ("qw", "qx", "qy", "qz", "qw_d", "qz_d"):
        np.testing.assert_array_equal(last[name], first[name])
    with pytest.raises(ValueError, match="quaternion.*'wxyz', 'xyzw'"):
        export.ExportOptions(quaternion="wxzy")


def test_offset_and_start_at_shift_every_position_and_nothing_else(problem, demo_flight):
    preset, z, start, target = problem
    base = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=25.0))
    offset = np.array([0.5, -1.0, 1.0])
    moved = export.read_sampled_csv(
        export.sampled_csv(preset, z, start, target, options=export.ExportOptions(rate_hz=25.0, offset_m=offset))
    )
    for names in (("x_d_m", "y_d_m", "z_d_m"), POSITION):
        np.testing.assert_allclose(columns(moved, names), columns(base, names) + offset, rtol=0, atol=1e-12)
    unchanged = [c for c in EXPECTED_COLUMNS if c not in {"x_d_m", "y_d_m", "z_d_m", *POSITION}]
    for name in unchanged:
        np.testing.assert_allclose(moved[name], base[name], rtol=0, atol=1e-12, err_msg=name)
    at = export.read_sampled_csv(
        export.sampled_csv(preset, z, start, target, options=export.ExportOptions(start_at_m=(2.0, 2.0, 1.0)))
    )
    np.testing.assert_allclose([at["x_d_m"][0], at["y_d_m"][0], at["z_d_m"][0]], [2.0, 2.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(columns(at, POSITION)[0], [2.0, 2.0, 1.0], atol=1e-12)
    # the polynomial file shifts the same way, exactly
    rows = export.read_polynomial_csv(
        export.polynomial_csv(preset, z, start, target, options=export.ExportOptions(offset_m=offset))
    )
    t = np.linspace(0, preset.trajectory.duration_s, 77)
    curve = FlightStructure(preset).curve(z, start, target)
    np.testing.assert_allclose(
        export.evaluate_polynomial_csv(rows, t)[:, :3], curve.evaluate(t)[:, :3] + offset, atol=1e-9
    )
    with pytest.raises(ValueError, match="offset_m: expected 3"):
        export.ExportOptions(offset_m=(1.0, 2.0))


def test_timescale_stretches_time_and_scales_rates_by_powers_of_one_over_s(problem, demo_flight):
    preset, z, start, target = problem
    s = 2.0
    base = export.read_sampled_csv(export.sampled_csv(preset, z, start, target, rate_hz=10.0))
    slow = export.read_sampled_csv(
        export.sampled_csv(preset, z, start, target, options=export.ExportOptions(rate_hz=5.0, timescale=s))
    )
    # same samples of the curve: the slow file at t' = s t
    np.testing.assert_allclose(slow["t_s"], s * base["t_s"], atol=1e-12)
    for order, names in enumerate(zip(*FLAT_DERIVATIVES, strict=True)):
        np.testing.assert_allclose(columns(slow, names), columns(base, names) / s**order, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(columns(slow, JERK), columns(base, JERK) / s**3, rtol=1e-10, atol=1e-12)
    # flatness of the slower reference: the base file's accelerations / s^2, jerk / s^3 and yaw rate / s
    from cop_app.core import flatness

    v = preset.vehicle
    acc = columns(base, ("ax_d_m_s2", "ay_d_m_s2", "az_d_m_s2")) / s**2
    expected = flatness.flat_state(
        acc,
        columns(base, JERK) / s**3,
        base["yaw_d_rad"],
        base["yaw_rate_d_rad_s"] / s,
        mass_kg=v.mass_kg,
        gravity_m_s2=v.gravity_m_s2,
    )
    np.testing.assert_allclose(columns(slow, ("qw_d", "qx_d", "qy_d", "qz_d")), expected.quat_wxyz, atol=1e-9)
    np.testing.assert_allclose(
        columns(slow, ("wx_d_rad_s", "wy_d_rad_s", "wz_d_rad_s")), expected.omega_body, rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(slow["thrust_d_n"], expected.thrust_n, rtol=1e-12)
    # the flight is flown again on the slower reference: it tracks it more closely than the original flight
    err_slow = np.linalg.norm(columns(slow, POSITION) - columns(slow, ("x_d_m", "y_d_m", "z_d_m")), axis=1)
    err_base = np.linalg.norm(columns(base, POSITION) - columns(base, ("x_d_m", "y_d_m", "z_d_m")), axis=1)
    assert np.max(err_slow) < 0.5 * np.max(err_base)
    # polynomial round trip: durations times s, evaluated at s t gives the original curve
    rows = export.read_polynomial_csv(
        export.polynomial_csv(preset, z, start, target, options=export.ExportOptions(timescale=s))
    )
    assert sum(d for d, _ in rows) == pytest.approx(s * preset.trajectory.duration_s)
    curve = FlightStructure(preset).curve(z, start, target)
    t = np.linspace(0, preset.trajectory.duration_s, 91)
    np.testing.assert_allclose(export.evaluate_polynomial_csv(rows, s * t), curve.evaluate(t), atol=1e-9)
    np.testing.assert_allclose(
        export.evaluate_polynomial_csv(rows, s * t, order=1), curve.evaluate(t, 1) / s, atol=1e-9
    )
    with pytest.raises(ValueError, match=r"timescale.*\[0.1, 10\]"):
        export.ExportOptions(timescale=0.0)


def test_the_scipy_flight_of_a_time_scaled_export_is_the_rk4_flight_at_scale_one(problem, demo_flight):
    """The path used for timescale != 1 (NumPy closed loop, DOP853) reproduces the compiled RK4 flight at s = 1."""
    preset, z, start, target = problem
    structure = FlightStructure(preset)
    t = np.arange(0, 301) * 0.02
    rk4, u_rk4, _ = export.trajectory._flight_rk4(preset, structure, z, start, target, t)
    scipy_states, u_scipy, source = export.trajectory._flight_scipy(preset, structure.curve(z, start, target), start, t)
    assert "DOP853" in source
    np.testing.assert_allclose(scipy_states[:, 0:3], rk4[:, 0:3], rtol=0, atol=5e-5)
    np.testing.assert_allclose(u_scipy, u_rk4.T if u_rk4.shape[0] == 4 else u_rk4, rtol=2e-3)


def test_yaw_wrapped_or_unwrapped_is_stated_and_applied(problem, demo_flight):
    preset, z, start, target = problem
    z = z.copy()
    layout = FlightStructure(preset).layout
    w = layout.unpack(z[: layout.size], start, target)
    w[1:-1, 3, 0] += 2 * np.pi  # interior yaw way-points a turn further: yaw spans more than 2 pi
    z[: layout.size] = layout.pack(w)
    bundle_u = export.export_bundle(preset, z, start, target, fmt="csv", options=export.ExportOptions(rate_hz=20.0))
    bundle_w = export.export_bundle(
        preset, z, start, target, fmt="csv", options=export.ExportOptions(rate_hz=20.0, yaw="wrapped")
    )
    unwrapped = export.read_sampled_csv(bundle_u.main[1].decode())["yaw_d_rad"]
    wrapped = export.read_sampled_csv(bundle_w.main[1].decode())["yaw_d_rad"]
    assert np.max(unwrapped) > np.pi and np.all(wrapped > -np.pi) and np.all(wrapped <= np.pi)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(unwrapped), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(unwrapped), atol=1e-12)
    assert bundle_u.metadata["yaw"].startswith("unwrapped") and bundle_w.metadata["yaw"].startswith("wrapped")
    with pytest.raises(ValueError, match="yaw: 'wrapped' applies to the sampled CSV only"):
        export.polynomial_csv(preset, z, start, target, options=export.ExportOptions(yaw="wrapped"))


# ------------------------------------------------------------------------------------------------ feasibility
LIMITS = (
    "speed_max_m_s",
    "acceleration_max_m_s2",
    "thrust_max_n",
    "thrust_min_n",
    "rotor_speed_max_rev_s",
    "rotor_speed_min_rev_s",
    "tilt_max_deg",
    "body_rate_xy_max_rad_s",
    "yaw_rate_max_rad_s",
    "z_min_m",
)


def _limits_preset(preset, **limits):
    """The preset with some limits replaced (envelope keys, vehicle rotor speeds); only the report reads them."""
    env = {k: v for k, v in limits.items() if k in {f.name for f in dataclasses.fields(preset.envelope)}}
    veh = {k: v for k, v in limits.items() if k.startswith("rotor_speed")}
    env_preset = dataclasses.replace(preset.envelope, **env)
    return dataclasses.replace(preset, envelope=env_preset, vehicle=dataclasses.replace(preset.vehicle, **veh))


def test_feasibility_report_flags_each_limit_a_trajectory_exceeds(problem, demo_flight):
    preset, z, start, target = problem
    traj = export.exported_trajectory(preset, z, start, target, export.ExportOptions(rate_hz=50.0))
    # generous limits: everything passes
    v = preset.vehicle
    loose = _limits_preset(
        preset,
        speed_max_m_s=50.0,
        acceleration_max_m_s2=100.0,
        tilt_max_deg=89.0,
        body_rate_xy_max_rad_s=50.0,
        yaw_rate_max_rad_s=50.0,
        rotor_speed_max_rev_s=v.rotor_speed_max_rev_s * 3,
    )
    report = export.feasibility_of(loose, traj, floor_z_m=-100.0)
    assert report.ok and report.status == "feasible", report.to_text()
    assert [c.name for c in report.checks] == list(LIMITS)
    measured = {c.name: c.value for c in report.checks}
    # independent maxima of the file's own columns
    X = traj.flight_states
    assert measured["speed_max_m_s"] == pytest.approx(
        max(np.linalg.norm(traj.reference[:, 4:7], axis=1).max(), np.linalg.norm(X[:, 7:10], axis=1).max())
    )
    assert measured["z_min_m"] == pytest.approx(min(traj.reference[:, 2].min(), X[:, 2].min()))
    # each limit set just past the measured value is flagged, and only that one
    for name in LIMITS:
        value = measured[name]
        tighter = value * 0.98 if name.endswith("max_m_s") or "max" in name else value + 0.01 * (1 + abs(value))
        if name == "thrust_max_n":  # the thrust limit follows from the rotor limit
            tight = _limits_preset(loose, rotor_speed_max_rev_s=np.sqrt(0.98 * value / (4 * v.kf)))
        elif name == "thrust_min_n":
            tight = _limits_preset(loose, rotor_speed_min_rev_s=np.sqrt(1.02 * value / (4 * v.kf)))
        elif name in ("rotor_speed_max_rev_s", "rotor_speed_min_rev_s"):
            tight = _limits_preset(loose, **{name: tighter})
        elif name == "z_min_m":
            report = export.feasibility_of(loose, traj, floor_z_m=tighter)
            assert [c.name for c in report.checks if not c.ok] == ["z_min_m"]
            assert report.check("z_min_m").margin == pytest.approx(value - tighter)
            continue
        else:
            tight = _limits_preset(loose, **{name: tighter})
        report = export.feasibility_of(tight, traj, floor_z_m=-100.0)
        flagged = [c.name for c in report.checks if not c.ok]
        expected = {name} | ({"thrust_max_n"} if name == "rotor_speed_max_rev_s" else set())
        expected |= {"rotor_speed_max_rev_s"} if name == "thrust_max_n" else set()
        expected |= {"thrust_min_n"} if name == "rotor_speed_min_rev_s" else set()
        expected |= {"rotor_speed_min_rev_s"} if name == "thrust_min_n" else set()
        assert name in flagged and set(flagged) <= expected, (name, flagged)
        assert report.status == "infeasible" and any(line.startswith(name) for line in report.violations)
        assert "NO" in report.to_text()


def test_a_faster_and_lower_copy_of_a_trajectory_fails_the_lab_envelope(problem, demo_flight):
    """Built to exceed: the same plan flown 3x faster and 1 m lower fails speed, acceleration, tilt, body rates and
    the floor; at its planned speed those margins are positive or smaller."""
    preset, z, start, target = problem
    lab = _limits_preset(
        preset, speed_max_m_s=1.5, acceleration_max_m_s2=2.5, tilt_max_deg=20.0, body_rate_xy_max_rad_s=2.0
    )
    slow = export.feasibility_report(lab, z, start, target, options=export.ExportOptions(rate_hz=50.0, timescale=2.0))
    fast = export.feasibility_report(
        lab,
        z,
        start,
        target,
        options=export.ExportOptions(rate_hz=50.0, timescale=0.4, offset_m=(0, 0, -1.0), floor_z_m=0.0),
    )
    failed = {c.name for c in fast.checks if not c.ok}
    assert {"speed_max_m_s", "acceleration_max_m_s2", "tilt_max_deg", "body_rate_xy_max_rad_s", "z_min_m"} <= failed
    for name in ("speed_max_m_s", "acceleration_max_m_s2", "tilt_max_deg", "body_rate_xy_max_rad_s"):
        assert slow.check(name).value < fast.check(name).value
    t = np.linspace(0.0, preset.trajectory.duration_s, 301)
    curve = FlightStructure(preset).curve(z, start, target)
    speeds = [
        np.linalg.norm(export.transformed_curve(curve, np.zeros(3), s).evaluate(s * t, 1)[:, :3], axis=1).max()
        for s in (2.0, 0.4)
    ]
    assert speeds[1] == pytest.approx(speeds[0] * 2.0 / 0.4, rel=1e-9)  # the reference: exactly 1/s


# -------------------------------------------------------------------------------------- polynomial variants
def _poly_rows(pieces=2, seed=0):
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0.5, 2.0)), rng.normal(size=(4, 8))) for _ in range(pieces)]


def _poly_text(rows, header, *, sep=",", trailing="", newline="\n", fmt=repr):
    body = newline.join(sep.join(fmt(x) for x in [d, *c.ravel().tolist()]) + trailing for d, c in rows)
    return header + trailing + newline + body + newline


HEADER = ",".join(POLY_CSV_HEADER)


@pytest.mark.parametrize(
    "variant",
    [
        "this module / crazyswarm2 single_piece.csv (duration)",
        "Crazyswarm takeoff.csv / crazyswarm2 traj0.csv (Duration)",
        "uav_trajectories savecsv (numpy.savetxt header: # duration)",
        "numpy.savetxt header with Duration",
        "trailing commas",
        "spaces after commas and CRLF",
        "comment lines before the header",
    ],
)
def test_every_polynomial_header_variant_parses(variant, tmp_path):
    rows = _poly_rows(3)
    if variant.startswith("this module"):
        text = _poly_text(rows, HEADER)
    elif variant.startswith("Crazyswarm"):
        text = _poly_text(rows, HEADER.replace("duration", "Duration", 1))
    elif "savetxt header: # duration" in variant or "savetxt header with" in variant:
        data = np.array([[d, *c.ravel()] for d, c in rows])
        path = tmp_path / "traj.csv"
        header = HEADER if "# duration" in variant else HEADER.replace("duration", "Duration", 1)
        np.savetxt(path, data, fmt="%.6f", delimiter=",", header=header)  # what uav_trajectories' savecsv calls
        text = path.read_text()
        assert text.startswith("# ")
        rows = [(float(f"{d:.6f}"), np.round(c, 6)) for d, c in rows]
    elif variant == "trailing commas":
        text = _poly_text(rows, HEADER, trailing=",")
    elif variant.startswith("spaces"):
        text = _poly_text(rows, HEADER.replace(",", ", "), sep=", ", newline="\r\n")
    else:
        text = "# a trajectory\n# generated elsewhere\n" + _poly_text(rows, HEADER)
    read = export.read_polynomial_csv(text)
    assert len(read) == 3
    for (d, c), (d2, c2) in zip(rows, read, strict=True):
        assert d2 == pytest.approx(d, abs=1e-6)
        np.testing.assert_allclose(c2, c, atol=1e-6)


def test_one_piece_polynomial_exports_are_split_exactly_or_refused(demo_preset):
    one = demo_preset.with_changes(trajectory={"pieces": 1})
    structure = FlightStructure(one)
    z = np.zeros(structure.n_dec)
    start, target = np.array(one.trajectory.start), one.trajectory.resolved_target()
    text = export.polynomial_csv(one, z, start, target)
    rows = export.read_polynomial_csv(text)
    assert len(rows) == 2 and rows[0][0] == rows[1][0] == pytest.approx(one.trajectory.duration_s / 2)
    assert np.loadtxt(text.splitlines(), delimiter=",", skiprows=1).shape == (2, 33)  # Crazyswarm's reader
    curve = structure.curve(z, start, target)
    t = np.linspace(0, one.trajectory.duration_s, 101)
    for order in range(4):
        np.testing.assert_allclose(export.evaluate_polynomial_csv(rows, t, order), curve.evaluate(t, order), atol=1e-9)
    with pytest.raises(ValueError, match="single_piece: a one-piece trajectory"):
        export.polynomial_csv(one, z, start, target, options=export.ExportOptions(single_piece="refuse"))


# -------------------------------------------------------------------------------------------------- C^3 joins
def test_n_jc_4_gives_jerk_continuous_joins_in_the_curve_and_in_the_file(demo_preset):
    jumps = {}
    for n_jc in (3, 4):
        preset = demo_preset.with_changes(trajectory={"n_jc": n_jc})
        structure = FlightStructure(preset)
        low, high = preset.trajectory.box()
        a = random_waypoints(structure.layout, low, high, np.random.default_rng(11))
        z = np.concatenate([a, np.zeros(3)])
        start, target = np.array(preset.trajectory.start), preset.trajectory.resolved_target()
        rows = export.read_polynomial_csv(export.polynomial_csv(preset, z, start, target))
        knots = np.cumsum([d for d, _ in rows])[:-1]
        eps = 1e-9
        left = export.evaluate_polynomial_csv(rows, knots - eps, order=3)
        right = export.evaluate_polynomial_csv(rows, knots + eps, order=3)
        jumps[n_jc] = np.max(np.abs(right - left))
        ends = export.evaluate_polynomial_csv(rows, [0.0, preset.trajectory.duration_s], order=3)
        if n_jc == 4:
            np.testing.assert_allclose(ends, 0.0, atol=1e-9)  # rest-to-rest in jerk too
            assert rows[0][1].shape == (4, 8)  # degree 7: the file's full width
    assert jumps[3] > 1e-2 and jumps[4] < 1e-6, jumps
