r"""Piecewise Bézier reference trajectories through way-points (paper Sec. II-C, Eq. ``beziercurvenumbers``).

The flat outputs are :math:`(x, y, z, \psi)` (``n_dim = 4``: positions in m, yaw in rad). The trajectory on
:math:`[0, T]` is made of :math:`n` Bézier pieces of equal duration :math:`h = T / n`; way-point :math:`i` sits at
:math:`t_i = i h`, :math:`i = 0, \dots, n`. Each way-point
:math:`\mathcal{P}_i \in \mathbb{R}^{n_\text{dim} \times n_\text{jc}}` holds the value and the first
:math:`n_\text{jc} - 1` time derivatives of every flat output, stored as ``W[i, dim, k]`` (shape
``(n + 1, 4, n_jc)``). Degree and number of control points follow the paper's Eq. ``beziercurvenumbers``:

.. math::
    d = 2 n_\text{jc} - 1 = n_c - 1 .

Piece :math:`i` with local time :math:`s = (t - t_i) / h \in [0, 1]` is

.. math::
    \mathcal{B}_i(s) = \sum_{j=0}^{d} c_{i,j}\, b_{j,d}(s), \qquad
    b_{j,d}(s) = \binom{d}{j} s^j (1 - s)^{d-j},

and its :math:`k`-th time derivative at the ends is a forward difference of the control points,

.. math::
    \frac{d^k \mathcal{B}_i}{dt^k}\Big|_{s=0} = \frac{d!}{(d-k)!\, h^k} \sum_{j=0}^{k} (-1)^{k-j} \binom{k}{j} c_{i,j},
    \qquad
    \frac{d^k \mathcal{B}_i}{dt^k}\Big|_{s=1} = \frac{d!}{(d-k)!\, h^k}
        \sum_{j=0}^{k} (-1)^{j} \binom{k}{j} c_{i,d-j}.

These triangular systems ("the linear system of equations which allows to obtain the control points of each
piece from its limit conditions", Sec. II-C) have the closed-form solution

.. math::
    c_{i,j} = \sum_{k=0}^{j} \binom{j}{k} \frac{(d-k)!}{d!} h^k\, \mathcal{P}_{i}^{(k)}, \qquad
    c_{i,d-j} = \sum_{k=0}^{j} \binom{j}{k} \frac{(d-k)!}{d!} (-h)^k\, \mathcal{P}_{i+1}^{(k)},
    \qquad j = 0, \dots, n_\text{jc} - 1,

so the first :math:`n_\text{jc}` control points come from the start way-point and the last :math:`n_\text{jc}`
from the end way-point; they never overlap because :math:`d + 1 = 2 n_\text{jc}`. The curve meets every way-point
condition exactly and is :math:`\mathcal{C}^{n_\text{jc}-1}` at the joins (e.g. quintic and
:math:`\mathcal{C}^2` for :math:`n_\text{jc} = 3`, which the controller needs for the feed-forward acceleration).

Deviation from the paper's text: Sec. II-C states :math:`\mathcal{C}^{d-1}` continuity; the construction it
describes (way-points fixing :math:`n_\text{jc}` conditions on each side, :math:`d = 2 n_\text{jc} - 1`) gives
:math:`\mathcal{C}^{n_\text{jc}-1}`, which is what this module delivers and tests. The paper also asks for
:math:`d \geq 2`; ``n_jc = 1`` (straight segments, :math:`d = 1`) is allowed here as the paper's own example.

Everything is linear in the way-points, so the module also returns the constant matrices that map the decision
vector :math:`\bm a` (the interior way-points, docs/DESIGN.md §4) to way-points and way-points to time samples, for use
inside a CasADi graph. Export to the Crazyswarm / ``uav_trajectories`` piecewise-polynomial CSV goes through the
power basis in local time :math:`\tau = t - t_i \in [0, h]`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import comb

N_DIM = 4
"""Flat outputs (x [m], y [m], z [m], yaw [rad])."""

POLY_CSV_DEGREE = 7
"""Polynomial degree of the Crazyswarm / uav_trajectories CSV (8 coefficients per flat output)."""

POLY_CSV_HEADER: list[str] = ["duration"] + [
    f"{name}^{j}" for name in ("x", "y", "z", "yaw") for j in range(POLY_CSV_DEGREE + 1)
]
"""Column names of the piecewise polynomial CSV: ``duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7``."""


# ----------------------------------------------------------------------------------------------------------------
# Small exact matrices of one piece
# ----------------------------------------------------------------------------------------------------------------


def _falling_factorial(d: int, k: int) -> float:
    """d! / (d - k)! (1 for k = 0)."""
    out = 1.0
    for m in range(k):
        out *= d - m
    return out


def _endpoint_maps(n_jc: int, piece_duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    r"""Control points of one piece as a linear map of its end way-points.

    Args:
        n_jc: joining conditions per way-point (>= 1); degree ``d = 2 n_jc - 1``.
        piece_duration_s: h [s].

    Returns:
        ``(P0, P1)``, each (d + 1, n_jc): ``c = P0 @ w_start + P1 @ w_end`` for one flat output, where
        ``w[k]`` is the k-th time derivative at the piece's start / end.
    """
    d = 2 * n_jc - 1
    h = float(piece_duration_s)
    p0 = np.zeros((d + 1, n_jc))
    p1 = np.zeros((d + 1, n_jc))
    for j in range(n_jc):
        for k in range(j + 1):
            scale = comb(j, k, exact=True) / _falling_factorial(d, k)
            p0[j, k] = scale * h**k
            p1[d - j, k] = scale * (-h) ** k
    return p0, p1


def _derivative_map(degree: int, order: int, piece_duration_s: float) -> np.ndarray:
    r"""Control points of the ``order``-th time derivative of a degree-``degree`` piece.

    .. math::
        \frac{d^r \mathcal{B}}{dt^r} = \frac{d!}{(d-r)!\, h^r} \sum_{j=0}^{d-r} \Delta^r c_j\, b_{j,d-r}(s)

    Returns:
        (degree - order + 1, degree + 1) matrix ``D`` with derivative control points ``D @ c``; requires
        ``order <= degree``.
    """
    diff = np.eye(degree + 1)
    for _ in range(order):
        diff = diff[1:] - diff[:-1]
    return diff * (_falling_factorial(degree, order) / float(piece_duration_s) ** order)


def _bernstein_basis(degree: int, s: np.ndarray) -> np.ndarray:
    """Bernstein polynomials b_{j,degree}(s), shape (M, degree + 1) for s of shape (M,)."""
    j = np.arange(degree + 1)
    binom = comb(degree, j)
    return binom * s[:, None] ** j * (1.0 - s[:, None]) ** (degree - j)


def _bernstein_to_monomial(degree: int) -> np.ndarray:
    r"""Matrix ``M`` (degree + 1, degree + 1) with monomial coefficients ``a = M @ c`` in :math:`s \in [0, 1]`.

    :math:`M_{jk} = \binom{d}{j}\binom{j}{k}(-1)^{j-k}` for :math:`k \leq j`.
    """
    m = np.zeros((degree + 1, degree + 1))
    for j in range(degree + 1):
        for k in range(j + 1):
            m[j, k] = comb(degree, j, exact=True) * comb(j, k, exact=True) * (-1) ** (j - k)
    return m


def _locate(times: ArrayLike, pieces: int, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Piece index and local time of each sample.

    Args:
        times: (M,) or scalar [s], clipped to [0, T].
        pieces: n.
        duration_s: T [s].

    Returns:
        ``(index (M,) int, s (M,) in [0, 1])``. A time exactly on a join may land on either adjacent piece.
    """
    t = np.clip(np.atleast_1d(np.asarray(times, dtype=float)).ravel(), 0.0, duration_s)
    h = duration_s / pieces
    index = np.clip(np.floor(t / h).astype(int), 0, pieces - 1)
    s = np.clip((t - index * h) / h, 0.0, 1.0)
    return index, s


def _check_order(order: int) -> int:
    if int(order) != order or order < 0:
        raise ValueError(f"derivative order must be a non-negative integer, got {order!r}")
    return int(order)


def _check_waypoints(waypoints: np.ndarray) -> np.ndarray:
    w = np.asarray(waypoints, dtype=float)
    if w.ndim != 3 or w.shape[0] < 2 or w.shape[1] != N_DIM or w.shape[2] < 1:
        raise ValueError(f"waypoints must have shape (n + 1 >= 2, {N_DIM}, n_jc >= 1), got {w.shape}")
    return w


def _check_duration(duration_s: float) -> float:
    if not np.isfinite(duration_s) or duration_s <= 0.0:
        raise ValueError(f"duration_s must be finite and > 0, got {duration_s!r}")
    return float(duration_s)


# ----------------------------------------------------------------------------------------------------------------
# Curve
# ----------------------------------------------------------------------------------------------------------------


def control_points_from_waypoints(waypoints: np.ndarray, duration_s: float) -> np.ndarray:
    r"""Control points of every piece from the way-points (closed form of Sec. II-C's linear system).

    Args:
        waypoints: (n + 1, 4, n_jc); ``W[i, dim, k]`` is the k-th time derivative of flat output ``dim`` at
            :math:`t_i = i T / n` (m/s^k for x, y, z; rad/s^k for yaw).
        duration_s: total duration T [s].

    Returns:
        (n, d + 1, 4) control points, ``d = 2 n_jc - 1`` (m or rad).
    """
    w = _check_waypoints(waypoints)
    duration_s = _check_duration(duration_s)
    pieces, _, n_jc = w.shape
    pieces -= 1
    p0, p1 = _endpoint_maps(n_jc, duration_s / pieces)
    return np.einsum("jk,idk->ijd", p0, w[:-1]) + np.einsum("jk,idk->ijd", p1, w[1:])


@dataclass(frozen=True, eq=False)
class PiecewiseBezier:
    """Piecewise Bézier curve of the flat outputs (x, y, z, yaw) with uniform piece duration.

    Attributes:
        control_points: (n, d + 1, 4) control points (m for x, y, z; rad for yaw); stored read-only.
        duration_s: total duration T [s]; piece i spans ``[i h, (i + 1) h]`` with ``h = T / n``.
    """

    control_points: np.ndarray
    duration_s: float

    def __post_init__(self) -> None:
        cp = np.array(self.control_points, dtype=float)
        if cp.ndim != 3 or cp.shape[0] < 1 or cp.shape[1] < 1 or cp.shape[2] != N_DIM:
            raise ValueError(f"control_points must have shape (n >= 1, d + 1 >= 1, {N_DIM}), got {cp.shape}")
        cp.setflags(write=False)
        object.__setattr__(self, "control_points", cp)
        object.__setattr__(self, "duration_s", _check_duration(self.duration_s))

    @classmethod
    def from_waypoints(cls, waypoints: np.ndarray, duration_s: float) -> PiecewiseBezier:
        """Curve through ``waypoints`` (n + 1, 4, n_jc) over ``duration_s`` [s]; see the module docstring."""
        return cls(control_points_from_waypoints(waypoints, duration_s), duration_s)

    @property
    def pieces(self) -> int:
        """Number of pieces n."""
        return self.control_points.shape[0]

    @property
    def degree(self) -> int:
        """Bézier degree d of every piece."""
        return self.control_points.shape[1] - 1

    @property
    def piece_duration_s(self) -> float:
        """Piece duration h = T / n [s]."""
        return self.duration_s / self.pieces

    @property
    def knots(self) -> np.ndarray:
        """(n + 1,) way-point times t_i = i h [s]."""
        return np.linspace(0.0, self.duration_s, self.pieces + 1)

    def evaluate(self, t: ArrayLike, order: int = 0) -> np.ndarray:
        """``order``-th time derivative of the flat outputs.

        Args:
            t: (M,) or scalar times [s], clipped to [0, T]. On a join either piece may be used; both agree up
                to order n_jc - 1.
            order: derivative order >= 0; zero above the degree.

        Returns:
            (M, 4) derivatives (m/s^order for x, y, z; rad/s^order for yaw).
        """
        order = _check_order(order)
        index, s = _locate(t, self.pieces, self.duration_s)
        d = self.degree
        if order > d:
            return np.zeros((index.size, N_DIM))
        dmap = _derivative_map(d, order, self.piece_duration_s)
        dcp = np.einsum("jk,ikd->ijd", dmap, self.control_points)  # (n, d - order + 1, 4)
        basis = _bernstein_basis(d - order, s)  # (M, d - order + 1)
        return np.einsum("mj,mjd->md", basis, dcp[index])


def waypoint_sample_operator(pieces: int, n_jc: int, duration_s: float, times: np.ndarray, order: int) -> np.ndarray:
    """Constant matrix from way-points to samples of the curve's ``order``-th derivative.

    ``PiecewiseBezier.from_waypoints(W, duration_s).evaluate(times, order).ravel() == L @ W.ravel()`` (row-major
    ravel of both sides), with the same piece assignment of the samples as ``evaluate``.

    Args:
        pieces: n >= 1.
        n_jc: joining conditions per way-point >= 1.
        duration_s: T [s].
        times: (M,) sample times [s], clipped to [0, T].
        order: derivative order >= 0 (all-zero rows above the degree ``2 n_jc - 1``).

    Returns:
        L, dense (M * 4, (n + 1) * 4 * n_jc); row ``m * 4 + dim``, column ``(i * 4 + dim) * n_jc + k``.
    """
    if pieces < 1 or n_jc < 1:
        raise ValueError(f"need pieces >= 1 and n_jc >= 1, got pieces={pieces}, n_jc={n_jc}")
    order = _check_order(order)
    duration_s = _check_duration(duration_s)
    index, s = _locate(times, pieces, duration_s)
    m = index.size
    n_cols = (pieces + 1) * N_DIM * n_jc
    out = np.zeros((m * N_DIM, n_cols))
    d = 2 * n_jc - 1
    if order > d:
        return out
    h = duration_s / pieces
    p0, p1 = _endpoint_maps(n_jc, h)
    piece_map = _derivative_map(d, order, h) @ np.hstack([p0, p1])  # (d - order + 1, 2 n_jc)
    gains = _bernstein_basis(d - order, s) @ piece_map  # (M, 2 n_jc): sample from (w_start, w_end) of one dim
    dims = np.arange(N_DIM)
    rows = np.arange(m)[:, None] * N_DIM + dims[None, :]  # (M, 4)
    k = np.arange(n_jc)
    start_cols = (index[:, None, None] * N_DIM + dims[None, :, None]) * n_jc + k[None, None, :]  # (M, 4, n_jc)
    cols = np.concatenate([start_cols, start_cols + N_DIM * n_jc], axis=2)  # (M, 4, 2 n_jc)
    out[rows[:, :, None], cols] = gains[:, None, :]
    return out


# ----------------------------------------------------------------------------------------------------------------
# Decision vector
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DecisionLayout:
    """Layout of the decision vector a: the interior way-points 1..n-1 (docs/DESIGN.md §4).

    ``a = waypoints[1:n].ravel()``, i.e. (n - 1, 4, n_jc) row-major. The start and final way-points are at rest:
    position and yaw given, every derivative zero.

    Attributes:
        pieces: n >= 1.
        n_jc: joining conditions per way-point >= 1.
    """

    pieces: int
    n_jc: int

    def __post_init__(self) -> None:
        if int(self.pieces) != self.pieces or self.pieces < 1:
            raise ValueError(f"pieces must be an integer >= 1, got {self.pieces!r}")
        if int(self.n_jc) != self.n_jc or self.n_jc < 1:
            raise ValueError(f"n_jc must be an integer >= 1, got {self.n_jc!r}")

    @property
    def size(self) -> int:
        """Length of a: (n - 1) * 4 * n_jc (48 for n = 5, n_jc = 3)."""
        return (self.pieces - 1) * N_DIM * self.n_jc

    @property
    def waypoint_shape(self) -> tuple[int, int, int]:
        """Shape (n + 1, 4, n_jc) of the full way-point array."""
        return (self.pieces + 1, N_DIM, self.n_jc)

    def pack(self, waypoints: np.ndarray) -> np.ndarray:
        """Decision vector (size,) of the interior entries of ``waypoints`` (n + 1, 4, n_jc)."""
        w = np.asarray(waypoints, dtype=float)
        if w.shape != self.waypoint_shape:
            raise ValueError(f"waypoints must have shape {self.waypoint_shape}, got {w.shape}")
        return w[1 : self.pieces].ravel().copy()

    def unpack(self, a: np.ndarray, start: np.ndarray, final: np.ndarray) -> np.ndarray:
        """Way-points (n + 1, 4, n_jc) from a (size,) and the rest-to-rest ends.

        Args:
            a: (size,) interior way-point entries.
            start: (4,) start (x, y, z [m], yaw [rad]); its derivatives are zero.
            final: (4,) final (x, y, z [m], yaw [rad]); its derivatives are zero.
        """
        a = np.asarray(a, dtype=float).ravel()
        if a.size != self.size:
            raise ValueError(f"decision vector must have {self.size} entries, got {a.size}")
        start = np.asarray(start, dtype=float).ravel()
        final = np.asarray(final, dtype=float).ravel()
        if start.shape != (N_DIM,) or final.shape != (N_DIM,):
            raise ValueError(f"start and final must have shape ({N_DIM},), got {start.shape} and {final.shape}")
        w = np.zeros(self.waypoint_shape)
        w[0, :, 0] = start
        w[-1, :, 0] = final
        w[1 : self.pieces] = a.reshape(self.pieces - 1, N_DIM, self.n_jc)
        return w

    def waypoint_operator(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Constant matrices of ``unpack``: ``unpack(a, s, f).ravel() == A_int @ a + A_start @ s + A_final @ f``.

        Returns:
            ``(A_int ((n + 1) 4 n_jc, size), A_start ((n + 1) 4 n_jc, 4), A_final ((n + 1) 4 n_jc, 4))``.
        """
        n_rows = int(np.prod(self.waypoint_shape))
        a_int = np.zeros((n_rows, self.size))
        offset = N_DIM * self.n_jc  # entries of way-point 0
        a_int[offset : offset + self.size] = np.eye(self.size)
        dims = np.arange(N_DIM)
        a_start = np.zeros((n_rows, N_DIM))
        a_start[dims * self.n_jc, dims] = 1.0
        a_final = np.zeros((n_rows, N_DIM))
        a_final[(self.pieces * N_DIM + dims) * self.n_jc, dims] = 1.0
        return a_int, a_start, a_final

    def box(self, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on a from a per-way-point box.

        Args:
            low: (4, n_jc) lower bounds of one interior way-point (units of ``W[i, dim, k]``).
            high: (4, n_jc) upper bounds, ``high >= low``.

        Returns:
            ``(lo (size,), hi (size,))``, the box tiled over the n - 1 interior way-points.
        """
        low = np.asarray(low, dtype=float)
        high = np.asarray(high, dtype=float)
        shape = (N_DIM, self.n_jc)
        if low.shape != shape or high.shape != shape:
            raise ValueError(f"low and high must have shape {shape}, got {low.shape} and {high.shape}")
        if np.any(high < low):
            raise ValueError("box needs high >= low element-wise")
        reps = self.pieces - 1
        return np.tile(low.ravel(), reps), np.tile(high.ravel(), reps)


def random_waypoints(layout: DecisionLayout, low: np.ndarray, high: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Decision vector (size,) drawn uniformly in ``layout.box(low, high)`` with the given generator."""
    lo, hi = layout.box(low, high)
    return rng.uniform(lo, hi)


# ----------------------------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------------------------


def to_power_basis(curve: PiecewiseBezier) -> np.ndarray:
    r"""Monomial coefficients of every piece in local time.

    Piece i is :math:`\sum_{j=0}^{d} c_{i,j}\, \tau^j`, :math:`\tau = t - t_i \in [0, h]` [s].

    Returns:
        (n, d + 1, 4) coefficients ``c[i, j, dim]`` (m/s^j for x, y, z; rad/s^j for yaw).
    """
    d = curve.degree
    monomial_s = np.einsum("jk,ikd->ijd", _bernstein_to_monomial(d), curve.control_points)
    scale = curve.piece_duration_s ** -np.arange(d + 1, dtype=float)
    return monomial_s * scale[None, :, None]


def polynomial_rows(curve: PiecewiseBezier, degree: int = POLY_CSV_DEGREE) -> np.ndarray:
    """Rows of the Crazyswarm / uav_trajectories piecewise polynomial CSV (header ``POLY_CSV_HEADER`` for 7).

    Args:
        curve: the trajectory; its degree must not exceed ``degree``.
        degree: polynomial degree of the file (7 for Crazyswarm); higher powers are zero-padded.

    Returns:
        (n, 1 + 4 (degree + 1)): ``duration [s], x^0..x^degree, y^0.., z^0.., yaw^0..`` in local time per piece.

    Raises:
        ValueError: if ``curve.degree > degree``.
    """
    if curve.degree > degree:
        raise ValueError(f"curve degree {curve.degree} exceeds the file's polynomial degree {degree}")
    coeffs = np.zeros((curve.pieces, degree + 1, N_DIM))
    coeffs[:, : curve.degree + 1] = to_power_basis(curve)
    per_dim = coeffs.transpose(0, 2, 1).reshape(curve.pieces, N_DIM * (degree + 1))
    durations = np.full((curve.pieces, 1), curve.piece_duration_s)
    return np.hstack([durations, per_dim])
