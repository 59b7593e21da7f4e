r"""Expanded empirical local observability Gramian (E2LOG), symbolic in CasADi.

The observability objective of the paper (Böhm et al., ICRA 2022, Sec. II-B "Observability
Metric", Eqs. ``e2log`` and ``u_e2log``) follows Preiss et al., "Simultaneous self-calibration and
navigation using trajectory optimization", IJRR 2018, Eqs. 8-16; docs/DESIGN.md §5.

**Augmented system.** The parameters are appended to the state and held constant,
:math:`x_a = (r, v, q, \omega, k_f, k_m) \in \mathbb{R}^{15}`,

.. math::
    \dot x_a = f_a(x_a, u) = \begin{bmatrix} f(x, u, p) \\ 0_2 \end{bmatrix},

with the rotor input :math:`u` (squared rotor speeds, (rev/s)^2) known and held constant over a
window. The sensors are a position sensor, an accelerometer (specific force in the body frame, no
drag model) and a gyroscope, :math:`n_h = 9`:

.. math::
    h(x_a, u) = \begin{bmatrix} r \\ \tfrac{k_f \sum_i u_i}{m} e_3 \\ \omega \end{bmatrix}, \qquad
    R = \operatorname{diag}(\sigma_r^2 I_3, \sigma_a^2 I_3, \sigma_\omega^2 I_3).

**Lie derivatives** (Preiss et al. Eqs. 8-10), by CasADi SX symbolic differentiation:

.. math::
    L^0 = h, \qquad L^{i+1} = \frac{\partial L^i}{\partial x_a} f_a(x_a, u), \qquad
    \nabla L^i = \frac{\partial L^i}{\partial x_a} \in \mathbb{R}^{9 \times 15}, \quad i = 0..\eta.

**Window Gramian** (Preiss et al. Eqs. 11-16). The sensitivity of the measurement at time
:math:`t_k + \tau` to :math:`x_a(t_k)` is approximated by its Taylor series
:math:`K(\tau) = \sum_{a=0}^{\eta} \tfrac{\tau^a}{a!} \nabla L^a`, and the window Gramian is its exact
integral over :math:`[0, H]`:

.. math::
    \widetilde W_{t_k,H} = \int_0^H K(\tau)^\top R^{-1} K(\tau)\, d\tau
    = \sum_{a,b=0}^{\eta} \frac{H^{a+b+1}}{(a+b+1)\, a!\, b!} (\nabla L^a)^\top R^{-1} \nabla L^b .

Note the denominator :math:`(a+b+1)\,a!\,b!` (not :math:`(a+b+1)!`) and that all cross terms
:math:`a \ne b` are kept. For a linear system :math:`\dot x = Ax + Bu`, :math:`y = Cx` the sum is the
truncated series of the exact Gramian :math:`\int_0^H e^{A^\top\tau} C^\top R^{-1} C e^{A\tau} d\tau` and
converges to it as :math:`\eta \to \infty` (tested).

**Evaluation.** With the coefficient matrix :math:`c_{ab} = H^{a+b+1} / ((a+b+1)\,a!\,b!)`, which is
:math:`H\,D\,\mathcal{H}\,D` with the Hilbert matrix :math:`\mathcal{H}` and
:math:`D = \operatorname{diag}(H^a / a!)`, hence positive definite, we factor :math:`c = U U^\top`
with :math:`U` *upper* triangular and sum, per whitened measurement row :math:`j` with
:math:`k_j = [\nabla L^0_j; \dots; \nabla L^\eta_j] \in \mathbb{R}^{(\eta+1) \times 15}`,

.. math::
    \widetilde W = \sum_{j=1}^{n_h} (U^\top k_j)^\top (U^\top k_j),

computing only the upper triangle. This is the same sum, positive semi-definite by construction,
and keeps the structural zeros of the high-order rows (the accelerometer rows vanish for
:math:`a \ge 1`, since :math:`\dot p = 0` and :math:`u` is constant) out of the low-order products.

**Objective** (paper Eq. ``u_e2log``; docs/DESIGN.md §5). Over the flight
:math:`\widetilde W_{\mathcal O} = \sum_k \widetilde W_{k\Delta t, \Delta t}` (paper Eq. ``e2log``) and

.. math::
    F_{\mathrm{E^2LOG}} = -\lambda_{\min}\!\left(P_c\, \widetilde W_{\mathcal O, pp}\, P_c\right),
    \qquad P_c = \operatorname{diag}(p_c),

restricted to the parameter block :math:`(k_f, k_m)`, a deviation (docs/DESIGN.md §5): the paper's
:math:`\sigma_{\min}` of the whole Gramian is governed by weakly observable *state* directions (at
hover the quaternion's norm and the heading give exactly zero), not by the parameters. ``'relative'``
scaling (default, a deviation) uses :math:`P_c`, ``'raw'`` uses the identity. The ``'schur'`` variant
replaces the block by the parameter information with the other states marginalised,
:math:`W_{pp} - W_{px} (W_{xx} + \epsilon I)^{-1} W_{xp}`.

Every function accepts CasADi symbols (``SX``/``MX``) so that the planner can embed it in a graph
along the closed-loop flight; the matrix helpers also accept numbers (``DM`` or numpy).
"""

from __future__ import annotations

import functools
import math
from typing import Any, TypeAlias

import casadi as ca
import numpy as np

from cop_app.config import MetricOptions, VehicleParams
from cop_app.core.model import NP, NU, NX, dynamics, specific_force_body

NXA = NX + NP
"""Augmented state dimension (r, v, q, omega, kf, km)."""

_LAMBDA_EPS = 1e-30
"""Default epsilon under the square root of :func:`lambda_min_sym2` (bias at most 1e-15)."""
_SCHUR_REL_EPS = 1e-9
"""Tikhonov term of the Schur complement, relative to the mean diagonal of W_xx."""

Matrix: TypeAlias = Any
"""What the matrix helpers accept: CasADi symbols or numbers, or numpy arrays."""


# --------------------------------------------------------------------------- quadrotor model


def augmented_dynamics(x, u, p, *, vehicle: VehicleParams) -> ca.SX | ca.MX:
    r"""f_a (15,) of the augmented state: :math:`(f(x, u, p), \dot p = 0)`.

    Args:
        x: (13,) state (r m, v m/s, quat_wxyz body→world, omega_body rad/s).
        u: (4,) squared rotor speeds, (rev/s)^2.
        p: (2,) parameters (kf N/(rev/s)^2, km m).
    """
    return ca.vertcat(dynamics(x, u, p, vehicle=vehicle), ca.DM.zeros(NP))


def measurement_model(x, u, p, *, vehicle: VehicleParams) -> ca.SX | ca.MX:
    """h (9,): position r [m] (world), specific force [m/s^2] (body), omega_body [rad/s]."""
    return ca.vertcat(x[0:3], specific_force_body(u, p, vehicle=vehicle), x[10:13])


def measurement_noise_inverse(metrics: MetricOptions) -> np.ndarray:
    """R^-1 (9, 9): inverse of diag(position_noise^2 x3, accel_noise^2 x3, gyro_noise^2 x3)."""
    std = np.repeat([metrics.position_noise_m, metrics.accel_noise_m_s2, metrics.gyro_noise_rad_s], 3)
    return np.diag(1.0 / std**2)


# --------------------------------------------------------------------------- generic E2LOG


def window_coefficients(window_s: float, order: int) -> np.ndarray:
    r"""(order+1, order+1) coefficients :math:`c_{ab} = H^{a+b+1} / ((a+b+1)\, a!\, b!)`."""
    a = np.arange(order + 1)
    scale = window_s**a / np.array([math.factorial(int(k)) for k in a], dtype=float)
    return window_s * np.outer(scale, scale) / (a[:, None] + a[None, :] + 1)


def _upper_factor(window_s: float, order: int) -> np.ndarray:
    r"""Upper-triangular U with :math:`U U^\top = c` (the window coefficients).

    :math:`c = H D \mathcal{H} D`; the Hilbert matrix is factored by Cholesky of its index-reversed
    copy, so the factor does not depend on the (possibly tiny) powers of H.
    """
    a = np.arange(order + 1)
    hilbert = 1.0 / (a[:, None] + a[None, :] + 1)
    flip = np.eye(order + 1)[::-1]
    upper_hilbert = flip @ np.linalg.cholesky(flip @ hilbert @ flip) @ flip
    scale = window_s**a / np.array([math.factorial(int(k)) for k in a], dtype=float)
    return math.sqrt(window_s) * scale[:, None] * upper_hilbert


def _whitening(R_inv: np.ndarray) -> np.ndarray:
    r"""T (n_h, n_h) with :math:`T^\top T = R^{-1}` (rows stay separate when R^-1 is diagonal)."""
    R_inv = np.asarray(R_inv, dtype=float)
    if R_inv.ndim != 2 or R_inv.shape[0] != R_inv.shape[1]:
        raise ValueError(f"R_inv: expected a square matrix, got shape {R_inv.shape}")
    if not np.allclose(R_inv, R_inv.T, rtol=1e-12, atol=0.0):
        raise ValueError("R_inv: expected a symmetric matrix")
    diag = np.diag(R_inv)
    if np.array_equal(R_inv, np.diag(diag)):
        if np.any(diag < 0):
            raise ValueError("R_inv: expected a positive semi-definite matrix")
        return np.diag(np.sqrt(diag))
    w, V = np.linalg.eigh(R_inv)
    if w.min() < -1e-12 * max(w.max(), 0.0):
        raise ValueError("R_inv: expected a positive semi-definite matrix")
    return np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T


def lie_derivatives(f_a: ca.SX, h: ca.SX, x_a: ca.SX, order: int) -> list[ca.SX]:
    r"""Lie derivatives :math:`L^0 = h, L^{i+1} = (\partial L^i / \partial x_a) f_a`, i = 0..order.

    Args:
        f_a: (n,) SX right-hand side of the augmented system in ``x_a`` (and the input).
        h: (n_h,) SX measurement model.
        x_a: (n,) SX symbols of the augmented state.
        order: eta >= 0.

    Returns:
        ``order + 1`` SX column vectors (n_h,), with the input held constant.
    """
    if order < 0:
        raise ValueError(f"order: expected an integer >= 0, got {order}")
    L = [h]
    for _ in range(order):
        # jacobian(...) @ f keeps more structural zeros than the forward-mode ca.jtimes here.
        L.append(ca.mtimes(ca.jacobian(L[-1], x_a), f_a))
    return L


def _window_gramian_expr(f_a: ca.SX, h: ca.SX, x_a: ca.SX, window_s: float, order: int, R_inv) -> ca.SX:
    """SX expression of the window Gramian (n, n), see the module docstring."""
    if not window_s > 0:
        raise ValueError(f"window_s: expected a positive window length, got {window_s}")
    n_h = h.numel()
    T = _whitening(R_inv)
    if T.shape != (n_h, n_h):
        raise ValueError(f"R_inv: expected shape ({n_h}, {n_h}), got {T.shape}")
    L = lie_derivatives(f_a, h, x_a, order)
    G = [ca.mtimes(ca.sparsify(ca.DM(T)), ca.jacobian(La, x_a)) for La in L]  # whitened gradients
    Ut = ca.DM(_upper_factor(window_s, order).T)  # lower triangular
    W = ca.SX(x_a.numel(), x_a.numel())
    for j in range(n_h):
        Z = ca.mtimes(Ut, ca.vertcat(*[Ga[j, :] for Ga in G]))
        W = W + ca.mtimes(Z.T, Z)
    # Only the upper triangle is kept and mirrored: the lower half's operations are never emitted.
    return ca.cse(ca.triu(W) + ca.triu(W, False).T)


def generic_window_gramian(
    f_a: ca.SX,
    h: ca.SX,
    x_a: ca.SX,
    u: ca.SX,
    window_s: float,
    order: int,
    R_inv: np.ndarray,
) -> ca.Function:
    r"""E2LOG window Gramian of any symbolic system as ``Function('W', [x_a, u], [W])``.

    Args:
        f_a: (n,) SX augmented right-hand side, a function of ``x_a`` and ``u``.
        h: (n_h,) SX measurement model, a function of ``x_a`` and ``u``.
        x_a: (n,) SX symbols (purely symbolic) of the augmented state.
        u: (n_u,) SX symbols of the input, held constant over the window.
        window_s: window length H [s].
        order: Lie-derivative order eta.
        R_inv: (n_h, n_h) symmetric positive semi-definite inverse measurement covariance.

    Returns:
        ``W(x_a, u) -> (n, n)``, symmetric positive semi-definite.
    """
    W = _window_gramian_expr(f_a, h, x_a, window_s, order, R_inv)
    return ca.Function("W", [x_a, u], [W], ["x_a", "u"], ["W"], {"cse": True})


@functools.lru_cache(maxsize=32)
def _quadrotor_window_gramian(
    vehicle: VehicleParams, window_s: float, order: int, noise: tuple[float, float, float]
) -> ca.Function:
    x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", NP)
    x_a = ca.vertcat(x, p)
    f_a = augmented_dynamics(x, u, p, vehicle=vehicle)
    h = measurement_model(x, u, p, vehicle=vehicle)
    R_inv = np.diag(1.0 / np.repeat(noise, 3) ** 2)
    W = _window_gramian_expr(f_a, h, x_a, window_s, order, R_inv)
    return ca.Function("W", [x, u, p], [W], ["x", "u", "p"], ["W"], {"cse": True})


def window_gramian_function(vehicle: VehicleParams, metrics: MetricOptions) -> ca.Function:
    r"""Quadrotor E2LOG window Gramian ``W(x[13], u[4], p[2]) -> W[15x15]`` (SX, cached).

        :math:`\widetilde W_{t_k, H}` of the augmented state :math:`x_a = (x, p)` for a window of length
        ``metrics.e2log_window_s`` with Lie derivatives up to ``metrics.e2log_order`` and the
        sensor noise of ``metrics``; ``x`` is the state at the window start and ``u`` the input
        (rev/s)^2 held over the window. The output is symmetric and structurally sparse (from order 4
    on, 24 structural zeros: cross terms between different axes of position and velocity; lower
    orders have more); index it or densify it as needed. The parameter block is
        ``W[13:15, 13:15]``; entries are in the raw units of x_a (kf in N/(rev/s)^2).
    """
    noise = (metrics.position_noise_m, metrics.accel_noise_m_s2, metrics.gyro_noise_rad_s)
    return _quadrotor_window_gramian(vehicle, float(metrics.e2log_window_s), int(metrics.e2log_order), noise)


# --------------------------------------------------------------------------- objective


def lambda_min_sym2(M: Matrix, eps: float = _LAMBDA_EPS) -> Matrix | float:
    r"""Smallest eigenvalue of a symmetric 2x2 matrix in closed form.

    .. math::
        \lambda_{\min} = \tfrac{a + c}{2} - s, \qquad
        s = \sqrt{\left(\tfrac{a - c}{2}\right)^2 + b^2 + \epsilon},

    with :math:`M = [[a, b], [b, c]]` (b is the mean of the off-diagonal entries). The tiny
    :math:`\epsilon` keeps the gradient finite at repeated eigenvalues and biases the value by at
    most :math:`\sqrt\epsilon`. When :math:`a + c \ge 0` (always for a Gramian) the same number is
    evaluated as :math:`(ac - b^2 - \epsilon) / (\tfrac{a + c}{2} + s)`, which avoids the
    cancellation of the first form when :math:`a \gg c` (kf's information dwarfs km's in raw
    units); otherwise the first form, which then has no cancellation.

    Args:
        M: (2, 2) SX/MX/DM, or numpy (..., 2, 2) (batched).

    Returns:
        Same kind as ``M``: a scalar SX/MX/DM, or a numpy array of shape (...) (float for a 2x2).
    """
    if isinstance(M, ca.SX | ca.MX | ca.DM):
        a, b, c = M[0, 0], 0.5 * (M[0, 1] + M[1, 0]), M[1, 1]
        mean, s = 0.5 * (a + c), ca.sqrt((0.5 * (a - c)) ** 2 + b**2 + eps)
        return ca.if_else(mean >= 0, (a * c - b**2 - eps) / (mean + s), mean - s)
    M = np.asarray(M, dtype=float)
    a, b, c = M[..., 0, 0], 0.5 * (M[..., 0, 1] + M[..., 1, 0]), M[..., 1, 1]
    mean, s = 0.5 * (a + c), np.sqrt((0.5 * (a - c)) ** 2 + b**2 + eps)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(mean >= 0, (a * c - b**2 - eps) / (mean + s), mean - s)
    return float(out) if out.ndim == 0 else out


def _schur_eps(trace_xx):
    return _SCHUR_REL_EPS * trace_xx / NX


def parameter_information(W_O: Matrix, p_c, metrics: MetricOptions) -> Matrix:
    r"""Information (2, 2) on (kf, km) from an augmented Gramian, per ``metrics``.

    ``e2log_variant == 'block'``: the parameter block :math:`W_{pp} = W_O[13{:}15, 13{:}15]`.
    ``e2log_variant == 'schur'``: the other states marginalised,

    .. math:: W_{pp} - W_{px} (W_{xx} + \epsilon I)^{-1} W_{xp}, \qquad
              \epsilon = 10^{-9}\, \operatorname{tr}(W_{xx}) / 13 .

    The Tikhonov term is needed because :math:`W_{xx}` is singular or nearly so. At level attitude
    with :math:`\omega = 0` (hover) it is exactly singular: the quaternion's norm direction and the
    heading move no measurement (tested). Elsewhere the norm direction leaks into the predicted
    specific force, because ``model.rotation_matrix`` is not homogeneous in q (a model artefact,
    also tested), but a single 0.1-s window still sees some directions only weakly (smallest
    eigenvalue of W_xx about 1e-7 against 4e3 at the defaults). The term can only lower the
    result: the Schur complement never exceeds the block (in the positive semi-definite order).

    With ``e2log_scaling == 'relative'`` both sides are scaled by :math:`\operatorname{diag}(p_c)`,
    i.e. the information on :math:`\ln k_f, \ln k_m` (relative parameter errors).

    Args:
        W_O: (15, 15) SX/MX/DM or numpy (..., 15, 15) augmented Gramian (raw units).
        p_c: (2,) nominal parameters (kf, km) used for the relative scaling.
        metrics: ``e2log_variant`` and ``e2log_scaling``.

    Returns:
        (2, 2) of the kind of ``W_O`` (numpy: (..., 2, 2)).
    """
    if metrics.e2log_variant not in ("block", "schur"):
        raise ValueError(f"metrics.e2log_variant: {metrics.e2log_variant!r}; expected 'block' or 'schur'")
    if metrics.e2log_scaling not in ("relative", "raw"):
        raise ValueError(f"metrics.e2log_scaling: {metrics.e2log_scaling!r}; expected 'relative' or 'raw'")
    if isinstance(W_O, ca.SX | ca.MX | ca.DM):
        return _symbolic_information(W_O, p_c, metrics)
    return _numeric_information(np.asarray(W_O, dtype=float), p_c, metrics)


def _symbolic_information(W_O, p_c, metrics: MetricOptions):
    """:func:`parameter_information` of a (15, 15) CasADi Gramian, as a CasADi (2, 2) expression."""
    if W_O.shape != (NXA, NXA):
        raise ValueError(f"W_O: expected shape ({NXA}, {NXA}), got {W_O.shape}")
    W_pp = W_O[NX:NXA, NX:NXA]
    if metrics.e2log_variant == "schur":
        W_xx, W_xp = W_O[0:NX, 0:NX], W_O[0:NX, NX:NXA]
        reg = W_xx + _schur_eps(ca.trace(W_xx)) * ca.DM.eye(NX)
        W_pp = W_pp - ca.mtimes(W_xp.T, ca.solve(ca.densify(reg), ca.densify(W_xp)))
    if metrics.e2log_scaling == "relative":
        P = ca.diag(ca.vertcat(p_c[0], p_c[1]))
        W_pp = ca.mtimes(ca.mtimes(P, W_pp), P)
    return W_pp


def _numeric_information(W: np.ndarray, p_c, metrics: MetricOptions) -> np.ndarray:
    """:func:`parameter_information` of numpy Gramians (..., 15, 15): (..., 2, 2)."""
    if W.shape[-2:] != (NXA, NXA):
        raise ValueError(f"W_O: expected shape (..., {NXA}, {NXA}), got {W.shape}")
    W_pp = W[..., NX:NXA, NX:NXA]
    if metrics.e2log_variant == "schur":
        W_xx, W_xp = W[..., 0:NX, 0:NX], W[..., 0:NX, NX:NXA]
        eps = _schur_eps(np.trace(W_xx, axis1=-2, axis2=-1))
        reg = W_xx + np.asarray(eps)[..., None, None] * np.eye(NX)
        W_pp = W_pp - np.swapaxes(W_xp, -1, -2) @ np.linalg.solve(reg, W_xp)
    if metrics.e2log_scaling == "relative":
        scale = np.asarray(p_c, dtype=float).reshape(NP)
        W_pp = W_pp * np.outer(scale, scale)
    return W_pp


def e2log_cost(W_O: Matrix, p_c, metrics: MetricOptions) -> Matrix | float:
    r"""F_E2LOG (paper Eq. ``u_e2log``) restricted to the parameters: :math:`-\lambda_{\min}` of
    :func:`parameter_information` (docs/DESIGN.md §5). Same kinds as :func:`parameter_information`.
    """
    return -lambda_min_sym2(parameter_information(W_O, p_c, metrics))


def window_lambda_min(W_k: Matrix, p_c, metrics: MetricOptions) -> Matrix | float:
    """lambda_min of one window's parameter information (for colouring a path by observability).

    Accepts numpy (..., 15, 15) to evaluate all windows of a flight at once.
    """
    return lambda_min_sym2(parameter_information(W_k, p_c, metrics))
