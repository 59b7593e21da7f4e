"""Tests of ``cop_app.export``: the files are checked against independent oracles, not against themselves.

* The sampled CSV is read back, its reference re-built by quintic Hermite interpolation of the exported samples
  and derivatives (``scipy.interpolate.BPoly.from_derivatives``) and flown with SciPy's DOP853 through the NumPy
  closed loop of :mod:`cop_app.reference`; the exported flight columns must match that flight.
* At the RK4 rate the exported rows must be the stored nominal flight of the compiled core.
* The polynomial CSV, evaluated by its own Horner reader, must be the Bézier curve.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BPoly

from cop_app import export, reference
from cop_app.bezier import POLY_CSV_HEADER, random_waypoints
from cop_app.flight import FlightStructure

EXPECTED_COLUMNS = (
    "t_s, x_d_m, y_d_m, z_d_m, yaw_d_rad, vx_d_m_s, vy_d_m_s, vz_d_m_s, yaw_rate_d_rad_s, ax_d_m_s2, ay_d_m_s2, "
    "az_d_m_s2, yaw_acc_d_rad_s2, jx_d_m_s3, jy_d_m_s3, jz_d_m_s3, x_m, y_m, z_m, qw, qx, qy, qz, vx_m_s, vy_m_s, "
    "vz_m_s, wx_rad_s, wy_rad_s, wz_rad_s, rotor1_rev_s, rotor2_rev_s, rotor3_rev_s, rotor4_rev_s"
).split(", ")
"""The brief's column list, written out independently of the module's constant."""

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
    text = export.sampled_csv(preset, z, start, target, rate_hz=100.0)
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
    np.testing.assert_array_equal([float(v) for v in meta["target"].split(",")], target)
    np.testing.assert_array_equal([float(v) for v in meta["start"].split(",")], start)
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
    assert blob.decode("utf-8") == export.sampled_csv(preset, z, start, target, rate_hz=50.0)
    name, blob = export.export_trajectory(preset, z, start, target, fmt="poly", label="point 3/a")
    assert name == "cop_demo_point-3-a_poly.csv"
    assert blob.decode("utf-8") == export.polynomial_csv(preset, z, start, target)
    name, _ = export.export_trajectory(preset, z, start, target, fmt="poly")
    assert name == "cop_demo_trajectory_poly.csv"


@pytest.mark.parametrize("rate", [0.0, 0.999, 1000.5, -5.0, float("nan"), float("inf"), "100", None, True])
def test_bad_rate_is_refused_naming_the_field_and_range(problem, rate):
    preset, z, start, target = problem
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
