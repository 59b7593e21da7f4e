r"""Chosen trajectories as files a robotics user can fly or replay, and whether a vehicle can fly them.

Two formats, both plain CSV text, each with a JSON sidecar of metadata (``<file>.json``):

**Sampled CSV** (``fmt="csv"``): the reference, its differential-flatness attitude, body rates and thrust, and the
nominal closed-loop flight on one uniform time grid :math:`t_k = k / f_s`, :math:`k = 0, \dots, \lfloor T' f_s
\rfloor`. One column-header line (:func:`sampled_columns`, units in the names), then one row per sample, every
number written with Python's shortest round-trip ``repr`` (lossless). No comment lines by default, so
``pandas.read_csv``, ``numpy.genfromtxt(names=True, delimiter=",")``, ``numpy.loadtxt(skiprows=1)`` and
``csv.DictReader`` read it with their default arguments; ``metadata="comments"`` puts the metadata back as
``# key: value`` lines above the header instead (:func:`read_sampled_csv` reads both).

* Reference columns: the flat outputs :math:`\sigma = (x, y, z, \psi)` of the piecewise Bézier curve (paper
  Sec. II-C) and their time derivatives :math:`\sigma^{(k)}(t_k)`, :math:`k = 0..2` for all four and :math:`k = 3`
  (jerk) for the positions, evaluated exactly at any rate.
* Flatness columns (:mod:`cop_app.core.flatness`): the attitude the Lee controller aims for at zero tracking error
  (quaternion ``q*_d``), the body rates ``w*_d_rad_s`` it implies and the collective thrust ``thrust_d_n`` =
  :math:`m \|\ddot r_d + g e_3\|`: what ``cmdFullState`` and other full-state set-points take.
* Flight columns: the nominal closed loop (plant and Lee controller at the nominal :math:`(k_f, k_m)`,
  docs/DESIGN.md §3 and §5) integrated by the fixed-step RK4 of :mod:`cop_app.core.flight` (step :math:`\Delta t`), resampled by
  linear interpolation between RK4 samples,

  .. math::
      z(t) = (1 - w)\, z_j + w\, z_{j+1}, \qquad j = \lfloor t / \Delta t \rfloor, \quad w = t/\Delta t - j,

  so at :math:`f_s = 1 / \Delta t` the rows *are* the stored RK4 states. The quaternion takes the direction of that
  interpolation and the interpolated length of its two RK4 samples,

  .. math::
      q(t) = \frac{(1 - w)\, q_j + w\, q_{j+1}}{\|(1 - w)\, q_j + w\, q_{j+1}\|}
             \big((1 - w) \|q_j\| + w \|q_{j+1}\|\big),

  so the RK4 samples are reproduced exactly. Rotor speeds are :math:`\omega_i = \operatorname{sign}(u_i)
  \sqrt{|u_i|}` [rev/s] of the interpolated squared speeds :math:`u_i`. With a time scale other than 1 the
  closed loop is flown again on the scaled reference by :func:`cop_app.benchmark.reference.simulate_scipy`'s NumPy
  closed loop and SciPy's DOP853 (rtol 1e-9), since a slower or faster reference is a different flight.

**Polynomial CSV** (``fmt="poly"``): the piecewise-polynomial format of Crazyswarm's ``uav_trajectory.py``,
crazyswarm2 and ``uav_trajectories``: header :data:`cop_app.core.bezier.POLY_CSV_HEADER`, one row per Bézier piece
with its duration and the power-basis coefficients in local time :math:`\tau = t - t_i \in [0, h]`,
:math:`\sigma_d(t) = \sum_{j=0}^{7} c_{i,d,j}\, \tau^j`, no comment lines. A one-piece curve is split exactly
at its middle into two pieces (Crazyswarm's loader reads a one-row file as a 1-D array and fails), or refused
with ``single_piece="refuse"``.

**Export options** (:class:`ExportOptions`): an offset (or the point the file starts at) added to every position,
a time scale :math:`s` (:math:`t' = s t`, so speeds scale by :math:`1/s`, accelerations by :math:`1/s^2`, jerk
by :math:`1/s^3`, body rates by :math:`1/s`), yaw unwrapped (continuous, as planned) or wrapped to
:math:`(-\pi, \pi]` (sampled CSV only: a polynomial's yaw must stay continuous), the quaternion order
(``wxyz`` scalar first, or ``xyzw`` scalar last as ROS), and metadata in a sidecar or in comment lines.
Translation leaves the closed loop unchanged (the controller sees only errors), so the flight is shifted, not
flown again.

Frames: world frame z up (gravity along :math:`-e_3`); quaternions Hamilton, rotating body vectors into the
world frame (:math:`v_\text{world} = R(q)\, v_\text{body}`); body rates in the body frame; rotors numbered as in
the vehicle's layout (:mod:`cop_app.core.model`).

**Feasibility** (:func:`feasibility_report`): speed, acceleration, collective thrust, rotor speeds, tilt, body
rates and the lowest z of the exported reference (flatness) *and* its nominal flight, against the preset's
``[envelope]`` limits and the vehicle's rotor limits; each with value, limit, margin and where it peaks.

This module is application code: it reads the compiled flight through :func:`cop_app.core.flight.get_flight` and the
curve through :class:`cop_app.core.flight.FlightStructure`, and writes nothing to disk itself.

Modules: :mod:`.options` (options, columns, checks), :mod:`.trajectory` (the exported curve and its flight),
:mod:`.feasibility`, :mod:`.sampled` (sampled CSV), :mod:`.polynomial` (polynomial CSV), :mod:`.bundle`
(:func:`export_bundle`, :func:`export_trajectory`); this package re-exports their public names.
"""

from cop_app.io.export.bundle import (
    ExportBundle,
    export_bundle,
    export_trajectory,
)
from cop_app.io.export.feasibility import (
    FeasibilityReport,
    LimitCheck,
    feasibility_of,
    feasibility_report,
)
from cop_app.io.export.options import (
    FORMATS,
    METADATA_MODES,
    QUATERNION_ORDERS,
    RATE_RANGE_HZ,
    REFERENCE_COLUMNS,
    SAMPLED_COLUMNS,
    SAMPLED_FORMAT,
    SINGLE_PIECE_MODES,
    TIMESCALE_RANGE,
    YAW_MODES,
    ExportError,
    ExportOptions,
    sampled_columns,
    wrap_angle,
)
from cop_app.io.export.polynomial import (
    evaluate_polynomial_csv,
    polynomial_csv,
    read_polynomial_csv,
)
from cop_app.io.export.sampled import (
    read_sampled_csv,
    sampled_csv,
    sampled_table,
)
from cop_app.io.export.trajectory import (
    ExportedTrajectory,
    PolynomialCurve,
    exported_trajectory,
    sample_times,
    split_pieces,
    transformed_curve,
)

__all__ = [
    "ExportBundle",
    "ExportError",
    "ExportOptions",
    "ExportedTrajectory",
    "FORMATS",
    "FeasibilityReport",
    "LimitCheck",
    "METADATA_MODES",
    "PolynomialCurve",
    "QUATERNION_ORDERS",
    "RATE_RANGE_HZ",
    "REFERENCE_COLUMNS",
    "SAMPLED_COLUMNS",
    "SAMPLED_FORMAT",
    "SINGLE_PIECE_MODES",
    "TIMESCALE_RANGE",
    "YAW_MODES",
    "evaluate_polynomial_csv",
    "export_bundle",
    "export_trajectory",
    "exported_trajectory",
    "feasibility_of",
    "feasibility_report",
    "polynomial_csv",
    "read_polynomial_csv",
    "read_sampled_csv",
    "sample_times",
    "sampled_columns",
    "sampled_csv",
    "sampled_table",
    "split_pieces",
    "transformed_curve",
    "wrap_angle",
]
