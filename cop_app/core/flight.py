r"""Closed-loop flight with exact sensitivities, as compiled CasADi functions (paper Sec. III-A;
docs/DESIGN.md §5 and §9).

The closed loop :math:`\dot z = \phi(z, t, p)` with :math:`z = (x, \xi) \in \mathbb{R}^{16}`
(plant at the true ``p``, Lee controller at the nominal ``p_c``) is integrated with fixed-step
RK4, :math:`z_{k+1} = \Phi(z_k, t_k, p)`. The closed-loop state sensitivity (paper Eq. ``Pi``) is
the exact derivative of that discrete scheme,

.. math::
    \Pi_{k+1} = \frac{\partial \Phi}{\partial z} \Pi_k + \frac{\partial \Phi}{\partial p}, \quad
    \Pi_0 = 0, \qquad \Theta_k = \frac{\partial c}{\partial z}(z_k) \Pi_k

(no :math:`\partial c/\partial p` term: the controller uses ``p_c``), which converges to the
continuous sensitivity ODE (docs/DESIGN.md §5) as dt → 0. The objectives (paper Eqs. u_pi, u_theta):

.. math::
    F_\Pi = \int_0^T \|\Pi_r(t) D\|_F\,dt, \qquad F_\Theta = \int_0^T \|\Theta(t) D\|_F\,dt

with the **position rows** ``Pi_r`` only, trapezoidal quadrature over the RK4 samples, and
``D = diag(p_c)`` (relative sensitivities, the default; a documented deviation from the paper's
raw units, where d r/d kf ≈ 1e4 would swamp d r/d km ≈ 1e-4) or ``D = I`` (``raw``).
F_E2LOG (see :mod:`cop_app.core.observability`) sums the window Gramians at the nominal states.

Decision vector (optimiser's ``z``): the interior way-points ``a`` (:class:`DecisionLayout`,
48 numbers for the paper) followed by a 3-vector ``end_offset`` that moves the final way-point's
position away from the target to compensate the tracking lag (paper Sec. III-C, preconditioning).

Every function is built once per *structure* (vehicle, gains, T, pieces, n_jc, dt, metric
options) and compiled to C; start and target are inputs, so a new target needs no rebuild.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import subprocess
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from cop_app.config import MODEL_VERSION, Preset
from cop_app.core import envelope, observability
from cop_app.core.bezier import DecisionLayout, PiecewiseBezier, control_points_from_waypoints
from cop_app.core.codegen import DEFAULT_CFLAGS, cache_dir, compile_function, have_compiler, library_intact, source_hash
from cop_app.core.controller import NREF, lee_control
from cop_app.core.model import NP, NU, NX, dynamics

log = logging.getLogger(__name__)

NZ = NX + 3
"""Closed-loop state: plant (13) + position integrator (3)."""
N_CONSTRAINTS = 5
"""Constraint outputs g: rotor-limit KS aggregate (<= 0 feasible), end position error x, y, z (m),
flight-envelope KS aggregate (<= 0 feasible; :mod:`cop_app.core.envelope`)."""
GRADIENT_ROWS = ("F_Pi", "F_Theta", "F_E2LOG", "g_rotor", "end_error_sq_m2", "g_envelope")
"""Rows of :meth:`CompiledFlight.jacobian`: the three objectives, the rotor KS aggregate, the squared
distance of r(T) from the target (m^2) and the envelope KS aggregate: what the optimiser uses."""
N_PLAIN_ROWS = 4
"""Gradient rows after F_Pi and F_Theta: they depend on the states only (the plain-flight sweep)."""
N_ENVELOPE = len(envelope.FAMILIES)
"""Envelope output: the true (not smoothed) largest normalised term of each family, -1 when off."""


# ----------------------------------------------------------------------------- structure
@dataclass(frozen=True)
class FlightStructure:
    """Sizes derived from a preset: steps, pieces, way-point layout."""

    preset: Preset

    @property
    def n_steps(self) -> int:
        return self.preset.steps

    @property
    def pieces(self) -> int:
        return self.preset.trajectory.pieces

    @property
    def steps_per_piece(self) -> int:
        return self.n_steps // self.pieces

    @property
    def dt(self) -> float:
        return self.preset.integrator.dt_s

    @property
    def layout(self) -> DecisionLayout:
        return DecisionLayout(pieces=self.pieces, n_jc=self.preset.trajectory.n_jc)

    @property
    def degree(self) -> int:
        return 2 * self.preset.trajectory.n_jc - 1

    @property
    def n_dec(self) -> int:
        """Optimiser variables: interior way-points + 3 end-offset entries."""
        return self.layout.size + 3

    @property
    def window_steps(self) -> int:
        return int(round(self.preset.metrics.e2log_window_s / self.dt))

    @property
    def n_windows(self) -> int:
        return self.n_steps // self.window_steps

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_steps + 1) * self.dt

    def structure_key(self) -> str:
        """Hash of everything that changes the expression graph (not start/target)."""
        p = self.preset
        t = dataclasses.asdict(p.trajectory)
        graph = {
            "model": MODEL_VERSION,
            "casadi": ca.__version__,
            "vehicle": dataclasses.asdict(p.vehicle),
            "controller": dataclasses.asdict(p.controller),
            "trajectory": {k: t[k] for k in ("duration_s", "pieces", "n_jc", "box_position_low", "box_position_high")},
            "envelope": dataclasses.asdict(p.envelope),
            "integrator": dataclasses.asdict(p.integrator),
            "metrics": dataclasses.asdict(p.metrics),
            "constraints": [p.planning.rotor_margin, p.planning.constraint_sharpness],
            "flights": p.evaluation.flights,
            "functions": list(CompiledFlight._names),
            "cflags": os.environ.get("COP_STUDIO_CFLAGS", DEFAULT_CFLAGS),
            "source": _numerics_source_hash(),
        }
        return hashlib.sha256(json.dumps(graph, sort_keys=True).encode()).hexdigest()[:16]

    def waypoints(self, z: np.ndarray, start: np.ndarray, target: np.ndarray) -> np.ndarray:
        """(n+1, 4, n_jc) way-points of an optimiser vector z = (a, end_offset)."""
        final = np.asarray(target, float).copy()
        final[:3] += z[self.layout.size :]
        return self.layout.unpack(np.asarray(z[: self.layout.size], float), np.asarray(start, float), final)

    def curve(self, z: np.ndarray, start: np.ndarray, target: np.ndarray) -> PiecewiseBezier:
        """The reference trajectory of an optimiser vector."""
        return PiecewiseBezier.from_waypoints(self.waypoints(z, start, target), self.preset.trajectory.duration_s)


def _numerics_source_hash() -> str:
    """Hash of the modules that shape the expression graph: a code change never reuses a stale library."""
    here = Path(__file__).resolve().parent
    return source_hash(
        here / name
        for name in ("model.py", "controller.py", "bezier.py", "observability.py", "envelope.py", "flight.py")
    )


def _linear_operator(fn, n_in: int) -> np.ndarray:
    """Matrix of a linear map R^n_in -> R^m by probing unit vectors."""
    cols = [np.ravel(fn(np.eye(n_in)[i])) for i in range(n_in)]
    return np.column_stack(cols)


def _control_point_operator(s: FlightStructure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant matrices mapping (a, start, final) to stacked control points, (n*(d+1)*4, .)."""
    T, n_jc, n = s.preset.trajectory.duration_s, s.preset.trajectory.n_jc, s.pieces
    A_int, A_start, A_final = s.layout.waypoint_operator()
    shape = (n + 1, 4, n_jc)
    C = _linear_operator(lambda w: control_points_from_waypoints(w.reshape(shape), T), (n + 1) * 4 * n_jc)
    return C @ A_int, C @ A_start, C @ A_final


def _stage_basis(s: FlightStructure) -> np.ndarray:
    """(3 stages * 3 orders * (d+1), steps_per_piece) Bernstein basis values with time derivatives.

    Column j holds, for the RK4 stage times t_j, t_j + dt/2, t_j + dt of step j within a piece,
    the weights of the d+1 control points for the position, velocity and acceleration.
    """
    local = np.arange(s.steps_per_piece) * s.dt
    h = s.preset.trajectory.duration_s / s.pieces
    rows = []
    for stage in (0.0, 0.5, 1.0):
        tau = np.clip(local + stage * s.dt, 0.0, h)
        rows += [_bernstein(s, tau, order) for order in range(3)]
    return np.vstack(rows)


def _bernstein(s: FlightStructure, tau: np.ndarray, order: int) -> np.ndarray:
    """(d+1, len(tau)) weights of the d+1 control points of one piece in the ``order``-th time
    derivative of the curve at local times ``tau`` (s)."""
    d, h = s.degree, s.preset.trajectory.duration_s / s.pieces
    weights = np.empty((d + 1, tau.size))
    for j in range(d + 1):
        cp = np.zeros((1, d + 1, 4))
        cp[0, j, 0] = 1.0
        weights[j] = PiecewiseBezier(control_points=cp, duration_s=h).evaluate(tau, order)[:, 0]
    return weights


def _sample_basis(s: FlightStructure, local_s: np.ndarray) -> list[np.ndarray]:
    """(d+1, len(local_s)) Bernstein weights of the position and its first three time derivatives
    at local times ``local_s`` (s) of one piece."""
    return [_bernstein(s, local_s, order) for order in range(4)]


def _reference_at_samples(s: FlightStructure, cp_pieces) -> list:
    """(4, N+1) reference x, y, z, yaw and its first three derivatives at every sample t_k = k dt.

    Linear in the control points (one constant basis per derivative order), so the envelope
    constraints on the reference cost a few matrix products in the graph.
    """
    d, n = s.degree, s.pieces
    h = s.preset.trajectory.duration_s / n
    inner = _sample_basis(s, np.arange(s.steps_per_piece) * s.dt)
    last = _sample_basis(s, np.array([h]))
    out = []
    for k in range(4):
        cols = [ca.reshape(cp_pieces[:, i], 4, d + 1) @ ca.DM(inner[k]) for i in range(n)]
        cols.append(ca.reshape(cp_pieces[:, n - 1], 4, d + 1) @ ca.DM(last[k]))
        out.append(ca.horzcat(*cols))
    return out


def _envelope_rows(s: FlightStructure, Z_path, U_path, ref_samples, beta: float):
    """Envelope constraint (KS aggregate, <= 0 feasible) and each family's true max (N_ENVELOPE,)."""
    terms = envelope.symbolic_terms(s.preset, Z_path, U_path, *ref_samples)
    if not terms:
        return ca.MX(-1.0), ca.DM.ones(N_ENVELOPE, 1) * -1.0
    stacked = ca.vertcat(*[row for rows in terms.values() for row in rows])
    fam_max = [ca.mmax(ca.vertcat(*terms[f])) if f in terms else ca.MX(-1.0) for f in envelope.FAMILIES]
    return _ks_max(stacked, beta), ca.vertcat(*fam_max)


# ----------------------------------------------------------------------------- symbolic steps
NSTAGE_REF = 3 * NREF
"""References per RK4 step: at t_k, t_k + dt/2 and t_k + dt (the two middle stages share one)."""


_SX_OPTIONS = {"cse": True, "der_options": {"cse": True}}
"""Common-subexpression elimination on every step function and its derivatives. With the nominal
parameters folded in and the references computed outside the step, the reverse sweep of the
sensitivity step went from 26,203 to 17,404 operations and the plain step from 1,700 to 1,161
(paper preset; ``Function.n_instructions``)."""


def _reference_function(s: FlightStructure) -> ca.Function:
    """One piece's control points ((d+1)*4,) -> its steps' references (30, steps_per_piece).

    Row block ``k`` of column ``j`` is the (10,) reference r_d, v_d, a_d, yaw_d at RK4 stage ``k``
    of step ``j``. The reference does not depend on the flight, so it is computed once per
    trajectory, outside the per-step (and per-flight) loop: an SX step (scalar code, faster here
    than CasADi's sparse matrix product) mapped over the piece's steps with the constant basis.
    """
    d = s.degree
    cp, basis = ca.SX.sym("cp", (d + 1) * 4), ca.SX.sym("basis", 9 * (d + 1))
    P = ca.reshape(cp, 4, d + 1)  # column j: control point j (x, y, z, yaw)

    def value(stage: int, order: int, rows: slice):
        k = stage * 3 + order
        return P[rows, :] @ basis[k * (d + 1) : (k + 1) * (d + 1)]

    out = []
    for stage in range(3):
        pos = value(stage, 0, slice(0, 4))
        out += [pos[0:3], value(stage, 1, slice(0, 3)), value(stage, 2, slice(0, 3)), pos[3]]
    step = ca.Function("step_references", [cp, basis], [ca.vertcat(*out)], _SX_OPTIONS)
    steps = step.map("piece_steps", "serial", s.steps_per_piece, [0], [])
    cp_mx = ca.MX.sym("cp", (d + 1) * 4)
    return ca.Function("piece_references", [cp_mx], [steps(cp_mx, ca.DM(_stage_basis(s)))])


def _closed_loop(z, ref, p, p_c, preset: Preset):
    x, xi = z[0:NX], z[NX:NZ]
    u, xi_dot = lee_control(x, xi, ref, p_c, vehicle=preset.vehicle, gains=preset.controller)
    return ca.vertcat(dynamics(x, u, p, vehicle=preset.vehicle), xi_dot), u


def _rk4(z, refs, p, p_c, preset: Preset, dt: float):
    k1, u = _closed_loop(z, refs[0], p, p_c, preset)
    k2, _ = _closed_loop(z + dt / 2 * k1, refs[1], p, p_c, preset)
    k3, _ = _closed_loop(z + dt / 2 * k2, refs[1], p, p_c, preset)
    k4, _ = _closed_loop(z + dt * k3, refs[2], p, p_c, preset)
    return z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), u


def _step_functions(s: FlightStructure) -> tuple[ca.Function, ca.Function]:
    """SX step functions: with sensitivities (nominal planning) and without (Monte Carlo).

    Both take the step's three stage references (30,). The controller runs at the nominal
    ``p_c`` and the sensitivities are only ever taken at the nominal plant, so both are numeric
    constants here and fold into the expression graph.
    """
    preset = s.preset
    p_nom = ca.DM(preset.vehicle.p_nominal)
    z, S = ca.SX.sym("z", NZ), ca.SX.sym("S", NZ * NP)
    ref3, p = ca.SX.sym("refs", NSTAGE_REF), ca.SX.sym("p", NP)
    refs = [ref3[k * NREF : (k + 1) * NREF] for k in range(3)]
    z_next, u = _rk4(z, refs, p, p_nom, preset, s.dt)
    Sm = ca.reshape(S, NZ, NP)
    # one forward-mode sweep, no dPhi/dz formed: [dPhi/dz, dPhi/dp] [S; I] and du/dz S (u does not
    # depend on the plant's p) share every intermediate derivative
    D = ca.jtimes(ca.vertcat(z_next, u), ca.vertcat(z, p), ca.vertcat(Sm, ca.DM.eye(NP)))
    S_next, theta = D[:NZ, :], D[NZ:, :]
    outs = [z_next, ca.reshape(S_next, NZ * NP, 1), u, ca.reshape(theta, NU * NP, 1)]
    at_p = ca.Function("sens_at_p", [z, S, ref3, p], outs)
    sens = ca.Function("sens_step", [z, S, ref3], at_p(z, S, ref3, p_nom), _SX_OPTIONS)
    err = ca.sqrt(ca.sumsqr(z[0:3] - refs[0][0:3]) + 1e-30)  # norm_2 has a NaN derivative at 0 (t = 0)
    plain = ca.Function("plain_step", [z, ref3, p], [z_next, u, err], _SX_OPTIONS)
    return sens, plain


def _final_reference(s: FlightStructure, cp_last):
    """Reference at t = T (end of the last piece): the final control point, at rest."""
    d = s.degree
    P = ca.reshape(cp_last, 4, d + 1)
    zero = ca.DM.zeros(3, 1)
    return ca.vertcat(P[0:3, d], zero, zero, P[3, d])


def _ks_max(g, beta: float):
    """Kreisselmeier-Steinhauser smooth maximum (an upper bound of max g)."""
    m = ca.mmax(g)
    return m + ca.log(ca.sum1(ca.sum2(ca.exp(beta * (g - m))))) / beta


def _per_step(adj, nadj: int):
    """Adjoints of ``nadj`` directions side by side, (r, c * nadj), to one column per sample with
    the directions stacked, (r * nadj, c): the layout a fold's per-step input takes."""
    c = adj.shape[1] // nadj
    return ca.vertcat(*[adj[:, i * c : (i + 1) * c] for i in range(nadj)])


def _reverse_steps(
    s: FlightStructure, sens: ca.Function, plain: ca.Function, n_sens: int, n_plain: int
) -> tuple[ca.Function, ca.Function]:
    """One backward step of the sensitivity and of the plain flight, for folding in reverse time.

    ``sens_back(lz, lS, z, S, refs, sZ, sS, sU, sTH) -> (lz', lS', a_refs)``: given the adjoints
    (``n_sens`` directions stacked) of step k's outputs z_{k+1}, S_{k+1} (carried ``l`` plus direct
    seeds ``s``), u_k and Theta_k, the adjoints of its inputs z_k, S_k and stage references.
    ``plain_back(lz, z, refs, sZ, sU) -> (lz', a_refs)`` likewise without sensitivities. The
    forward step is recomputed inside from z_k (SX), so the reverse fold needs no stored tape.
    ``sens`` and ``plain`` are the forward steps of :func:`_step_functions`.
    """
    p_nom = ca.DM(s.preset.vehicle.p_nominal)
    z, S, ref3 = ca.SX.sym("z", NZ), ca.SX.sym("S", NZ * NP), ca.SX.sym("refs", NSTAGE_REF)

    def back(name, outs, ins, n, carried):
        """Outputs ``outs`` of which the first ``carried`` are the fold's accumulators."""
        sizes = [o.numel() for o in outs]
        lam = [ca.SX.sym(f"l{i}", sizes[i] * n) for i in range(carried)]
        seeds = [ca.SX.sym(f"s{i}", r * n) for i, r in enumerate(sizes)]
        total = [lam[i] + seeds[i] if i < carried else seeds[i] for i in range(len(outs))]
        V = ca.vertcat(*[ca.reshape(t, r, n) for t, r in zip(total, sizes, strict=True)])
        adj = ca.jtimes(ca.vertcat(*outs), ca.vertcat(*ins), V, True)  # (sum of input sizes, n)
        rows = np.cumsum([0] + [x.numel() for x in ins])
        parts = [ca.reshape(adj[rows[i] : rows[i + 1], :], (rows[i + 1] - rows[i]) * n, 1) for i in range(len(ins))]
        return ca.Function(name, [*lam, *ins, *seeds], parts, _SX_OPTIONS)

    sens_back = back("sens_back", sens(z, S, ref3), [z, S, ref3], n_sens, 2)
    plain_back = back("plain_back", plain(z, ref3, p_nom)[:2], [z, ref3], n_plain, 1)
    return sens_back, plain_back


@dataclass
class SymbolicFlight:
    """The MX graphs of one structure, before compilation."""

    functions: dict[str, ca.Function]


class _FlightGraph:
    """The MX graph of one structure, built in named steps: the reference from the decision vector,
    the nominal flight with sensitivities, the metrics and constraints of a flown path, the two
    reverse sweeps, and the Monte-Carlo flights."""

    def __init__(self, s: FlightStructure):
        self.s, self.preset, self.N = s, s.preset, s.n_steps
        self.sens_step, self.plain_step = _step_functions(s)
        self.p_nom = self.preset.vehicle.p_nominal
        self.dec = ca.MX.sym("dec", s.n_dec)
        self.start, self.target = ca.MX.sym("start", 4), ca.MX.sym("target", 4)
        self.ins = [self.dec, self.start, self.target]
        self.back = list(range(self.N - 1, -1, -1))  # a reverse sweep visits steps N-1 .. 0
        self._reference()
        self._final_sample()
        self._windows()

    # ------------------------------------------------------------------ reference and start
    def _reference(self):
        s, d, n = self.s, self.s.degree, self.s.pieces
        C_int, C_start, C_final = _control_point_operator(s)
        a, offset = self.dec[: s.layout.size], self.dec[s.layout.size :]
        final = self.target + ca.vertcat(offset, 0)
        cps = C_int @ a + C_start @ self.start + C_final @ final  # (n*(d+1)*4,) piece-major
        cp_pieces = ca.reshape(cps, (d + 1) * 4, n)
        self.refs_all = _reference_function(s).map(n)(cp_pieces)  # (30, N): stage references of every step
        self.refs_of = ca.Function("refs_of", self.ins, [self.refs_all])  # its reverse: adjoints to dec
        self.ref_T = _final_reference(s, cp_pieces[:, n - 1])  # the reference at t = T
        self.ref_samples = _reference_at_samples(s, cp_pieces)  # envelope: reference and derivatives at t_k
        st = self.start
        self.z0 = ca.vertcat(st[0:3], ca.DM.zeros(3, 1), ca.cos(st[3] / 2), 0, 0, ca.sin(st[3] / 2), ca.DM.zeros(6, 1))

    def _final_sample(self):
        """Controller output and Theta at the final sample t = T."""
        v = self.preset.vehicle
        zs, Ss, rs = ca.MX.sym("zs", NZ), ca.MX.sym("Ss", NZ * NP), ca.MX.sym("rs", NREF)
        uT, _ = lee_control(zs[0:NX], zs[NX:NZ], rs, ca.DM(self.p_nom), vehicle=v, gains=self.preset.controller)
        thT = ca.jacobian(uT, zs) @ ca.reshape(Ss, NZ, NP)
        self.fT = ca.Function("final_u", [zs, Ss, rs], [uT, ca.reshape(thT, NU * NP, 1)])

    def _windows(self):
        """E2LOG: window Gramians at the nominal states, u held at the window start."""
        metrics = self.preset.metrics
        self.window_idx = list(range(0, self.N, self.s.window_steps))
        W_fn = observability.window_gramian_function(self.preset.vehicle, metrics)
        xk, uk, pk = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", NP)
        Wk = W_fn(xk, uk, pk)
        lam_k = observability.window_lambda_min(Wk, self.p_nom, metrics)
        # the block variant needs only the parameter block summed: SX drops everything else
        self.block_only = metrics.e2log_variant == "block"
        W_out = Wk[NX:, NX:] if self.block_only else Wk
        win = ca.Function("window", [xk, uk, pk], [W_out, lam_k])
        self.win_map = win.map("window_map", "serial", len(self.window_idx), [2], [0])

    # ------------------------------------------------------------------ flight and its metrics
    def nominal_flight(self):
        """(Z, S, U, TH, REF) at every sample t_0 .. t_N of the nominal flight with sensitivities."""
        N = self.N
        fold = self.sens_step.mapaccum("sens_fold", N, 2)  # both z and S are accumulators
        Z, Sa, U, TH = fold(self.z0, ca.DM.zeros(NZ * NP, 1), self.refs_all)
        uT, thT = self.fT(Z[:, N - 1], Sa[:, N - 1], self.ref_T)
        return (
            ca.horzcat(self.z0, Z),
            ca.horzcat(ca.DM.zeros(NZ * NP, 1), Sa),
            ca.horzcat(U, uT),
            ca.horzcat(TH, thT),
            ca.horzcat(self.refs_all[0:NREF, :], self.ref_T),
        )

    def sens_norms(self, S_all, TH_all):
        """Frobenius norms column by column of the scaled position and input sensitivities."""
        p = self.preset
        scale = self.p_nom if p.metrics.sensitivity_scaling == "relative" else np.ones(NP)  # column scales D
        S3 = ca.vertcat(*[S_all[j * NZ : j * NZ + 3, :] * float(scale[j]) for j in range(NP)])
        T4 = ca.vertcat(*[TH_all[j * NU : (j + 1) * NU, :] * float(scale[j]) for j in range(NP)])
        return ca.sqrt(ca.sum1(S3**2) + 1e-30), ca.sqrt(ca.sum1(T4**2) + 1e-30)

    def trapz(self, row):
        return self.s.dt * (ca.sum2(row) - 0.5 * (row[0] + row[row.shape[1] - 1]))

    def path_terms(self, Z_path, U_path):
        """F_E2LOG, per-window lambda_min, the constraints g and the envelope maxima from a path."""
        p, v, N = self.preset, self.preset.vehicle, self.N
        margin, beta = p.planning.rotor_margin, p.planning.constraint_sharpness
        W_sum, lam = self.win_map(Z_path[0:NX, self.window_idx], U_path[:, self.window_idx], ca.DM(self.p_nom))
        if self.block_only:
            W_O = ca.MX(NX + NP, NX + NP)
            W_O[NX:, NX:] = W_sum
        else:
            W_O = W_sum
        u_range = v.u_max - v.u_min
        g_hi = (U_path - v.u_max) / u_range + margin
        g_lo = (v.u_min - U_path) / u_range + margin
        g_rotor = _ks_max(ca.vertcat(g_hi, g_lo), beta)
        g_end = Z_path[0:3, N] - self.target[0:3]
        g_env, env_max = _envelope_rows(self.s, Z_path, U_path, self.ref_samples, beta)
        F_e2 = observability.e2log_cost(W_O, self.p_nom, p.metrics)
        return F_e2, lam, ca.vertcat(g_rotor, g_end, g_env), env_max

    # ------------------------------------------------------------------ gradients
    def heads(self) -> dict[str, ca.Function]:
        """What maps a flown path (Z, S, U, TH) and the decision to each group of gradient rows:
        one function per group, so a reverse sweep visits only the graph of its own rows."""
        N = self.N
        Zh, Sh = ca.MX.sym("Z", NZ, N + 1), ca.MX.sym("S", NZ * NP, N + 1)
        Uh, THh = ca.MX.sym("U", NU, N), ca.MX.sym("TH", NU * NP, N)
        uT, thT = self.fT(Zh[:, N], Sh[:, N], self.ref_T)
        pi_n, th_n = self.sens_norms(Sh, ca.horzcat(THh, thT))
        F_e2, _, g, _ = self.path_terms(Zh, ca.horzcat(Uh, uT))
        head_in = [Zh, Sh, Uh, THh, *self.ins]
        return {
            "sens": ca.Function("head_sens", head_in, [ca.vertcat(self.trapz(pi_n), self.trapz(th_n))]),
            "e2log": ca.Function("head_e2log", head_in, [F_e2]),
            "rotor": ca.Function("head_rotor", head_in, [g[0]]),
            "end_sq": ca.Function("head_end_sq", head_in, [ca.sumsqr(g[1:4])]),
            "envelope": ca.Function("head_envelope", head_in, [g[4]]),
        }

    def dec_rows(self, heads, groups, nominal, fold, accumulators, step_inputs):
        """d(rows)/d dec (rows, n_dec) of head groups [(name, rows)] at the forward pass ``nominal``
        (Z, S, U, TH): each head's direct dependence plus the way back through the flight, a
        reverse-time ``fold`` of one backward step fed by ``step_inputs(seeds)``."""
        N, ins = self.N, self.ins
        nadj = sum(n for _, n in groups)
        adj = [heads[name].reverse(n)(*nominal, *ins, ca.DM.zeros(n, 1), ca.DM.eye(n)) for name, n in groups]
        seeds = [_per_step(ca.horzcat(*[a[i] for a in adj]), nadj) for i in range(4)]  # Z, S, U, TH
        a_ref = fold(*accumulators(nadj), *step_inputs(*seeds))[-1][:, self.back]  # (30 nadj, N), step order
        a_ref = ca.horzcat(*[a_ref[i * NSTAGE_REF : (i + 1) * NSTAGE_REF, :] for i in range(nadj)])
        via_refs = self.refs_of.reverse(nadj)(*ins, ca.DM.zeros(NSTAGE_REF, N), a_ref)[0]
        return (ca.horzcat(*[a[4] for a in adj]) + via_refs).T

    def gradient_rows(self, Z_all, S_all, U_all, TH_all):
        """The optimiser's gradient rows (GRADIENT_ROWS) in two reverse sweeps, each after a single
        forward pass (CasADi's own reverse of a fold recomputes the forward pass; docs/DESIGN.md §9).

        Only F_Pi and F_Theta depend on the sensitivities: their 2 rows go backwards through the
        sensitivity recursion at the states of ``Z_all`` (the forward pass that also gives the
        values); the other 4 depend on the states alone and go backwards through the plain flight
        (4 directions: the end condition enters as ||e||^2, not as 3 rows). Returns (J_sens (2, n),
        J_plain (4, n)).
        """
        N, refs = self.N, self.refs_all
        heads = self.heads()
        rev_sens, rev_plain = _reverse_steps(self.s, self.sens_step, self.plain_step, 2, N_PLAIN_ROWS)
        back = self.back
        after = [k + 1 for k in back]  # step k is seeded with the adjoint of its output z_{k+1}
        J_sens = self.dec_rows(
            heads,
            [("sens", 2)],
            (Z_all, S_all, U_all[:, :N], TH_all[:, :N]),
            rev_sens.mapaccum("sens_back", N, 2),
            lambda m: (ca.DM.zeros(NZ * m, 1), ca.DM.zeros(NZ * NP * m, 1)),
            lambda sZ, sS, sU, sTH: (
                Z_all[:, back],
                S_all[:, back],
                refs[:, back],
                sZ[:, after],
                sS[:, after],
                sU[:, back],
                sTH[:, back],
            ),
        )
        Zq, Uq, _ = self.plain_step.mapaccum("plain_fold", N)(self.z0, refs, ca.repmat(ca.DM(self.p_nom), 1, N))
        Zq_all = ca.horzcat(self.z0, Zq)
        J_plain = self.dec_rows(
            heads,
            [("e2log", 1), ("rotor", 1), ("end_sq", 1), ("envelope", 1)],
            (Zq_all, ca.DM.zeros(NZ * NP, N + 1), Uq, ca.DM.zeros(NU * NP, N)),
            rev_plain.mapaccum("plain_back", N, 1),
            lambda m: (ca.DM.zeros(NZ * m, 1),),
            lambda sZ, _sS, sU, _sTH: (Zq_all[:, back], refs[:, back], sZ[:, after], sU[:, back]),
        )
        return J_sens, J_plain

    # ------------------------------------------------------------------ Monte Carlo
    def flight_functions(self) -> dict[str, ca.Function]:
        """Perturbed flights (Monte Carlo): no sensitivities, batched over the preset's flight
        count, and one flight at given parameters with its full states. The references, start
        state and final reference are shared: computed once, outside the map."""
        N, preset = self.N, self.preset
        plain_fold = self.plain_step.mapaccum("plain_fold", N)
        p_plant = ca.MX.sym("p", NP)
        refs_in, z0_in, refT_in = ca.MX.sym("refs", NSTAGE_REF, N), ca.MX.sym("z0", NZ), ca.MX.sym("ref_T", NREF)

        def error_row(Zp, Ep, ref_end):
            """Position error at every sample: the fold's per-step errors and the one at t = T."""
            return ca.horzcat(Ep, ca.sqrt(ca.sumsqr(Zp[0:3, N - 1] - ref_end[0:3]) + 1e-30))

        Zp, Up, Ep = plain_fold(z0_in, refs_in, ca.repmat(p_plant, 1, N))
        err_row = error_row(Zp, Ep, refT_in)
        mean_err = self.trapz(err_row) / preset.trajectory.duration_s
        single = ca.Function(
            "perturbed_one",
            [refs_in, z0_in, refT_in, p_plant],
            [mean_err, ca.mmax(err_row), ca.mmax(Up), Zp[:, N - 1]],
        )
        M = preset.evaluation.flights
        P_plant = ca.MX.sym("P", NP, M)
        batch = single.map("perturbed_map", "serial", M, [0, 1, 2], [])(self.refs_all, self.z0, self.ref_T, P_plant)
        Zf, Uf, Ef = plain_fold(self.z0, self.refs_all, ca.repmat(p_plant, 1, N))
        return {
            "perturbed": ca.Function("perturbed", [*self.ins, P_plant], batch),
            "flight": ca.Function(
                "flight",
                [*self.ins, p_plant],
                [ca.horzcat(self.z0, Zf), ca.horzcat(Uf, Uf[:, N - 1]), error_row(Zf, Ef, self.ref_T)],
            ),
        }


def build_symbolic(s: FlightStructure) -> SymbolicFlight:
    """Build every MX function of a structure (see :class:`CompiledFlight` for signatures)."""
    graph = _FlightGraph(s)
    names = ["dec", "start", "target"]
    Z_all, S_all, U_all, TH_all, REF_all = graph.nominal_flight()
    pi_n, th_n = graph.sens_norms(S_all, TH_all)
    F_e2log, lam_windows, g, env_max = graph.path_terms(Z_all, U_all)
    F = ca.vertcat(graph.trapz(pi_n), graph.trapz(th_n), F_e2log)
    J_sens, J_plain = graph.gradient_rows(Z_all, S_all, U_all, TH_all)
    fns = {
        "objectives": ca.Function("objectives", graph.ins, [F, g, env_max], names, ["F", "g", "envelope"]),
        "jac_sens": ca.Function("jac_sens", graph.ins, [F, g, env_max, J_sens], names, ["F", "g", "envelope", "J"]),
        "jac_plain": ca.Function("jac_plain", graph.ins, [J_plain], names, ["J"]),
        "nominal": ca.Function(
            "nominal",
            graph.ins,
            [Z_all, U_all, REF_all, pi_n, th_n, lam_windows, F, g, S_all, env_max],
            names,
            ["Z", "U", "REF", "pi_norm", "theta_norm", "lambda_min", "F", "g", "S", "envelope"],
        ),
        **graph.flight_functions(),
    }
    return SymbolicFlight(functions=fns)


# ----------------------------------------------------------------------------- compilation
@dataclass
class BuildInfo:
    """How the functions of a structure were obtained."""

    key: str
    mode: str  # "compiled-cached", "compiled-built", "virtual-machine"
    seconds: float
    libraries: dict[str, Path]


def _compile(sym: SymbolicFlight, key: str, directory: Path) -> dict[str, Path]:
    """Compile every function into its own library, two compiler processes at a time."""
    from concurrent.futures import ThreadPoolExecutor

    directory.mkdir(parents=True, exist_ok=True)
    # the reverse-mode libraries are by far the largest: start them first
    order = sorted(sym.functions, key=lambda n: not n.startswith("jac"))
    with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as pool:
        futures = {n: pool.submit(compile_function, sym.functions[n], key, directory) for n in order}
        return {n: f.result() for n, f in futures.items()}


def library_paths(key: str) -> dict[str, Path]:
    """Cached library of each compiled function of a structure key."""
    return {n: cache_dir() / f"cop_{key}_{n}.so" for n in CompiledFlight._names}


class CompiledFlight:
    """Numerical access to the flight functions of one preset structure.

    Functions (all numpy in, numpy out):
      * ``objectives(z, start, target) -> (F (3,), g (5,))``
      * ``evaluate(z, start, target) -> (F, g, envelope (7,))``: also each envelope family's true max
      * ``jacobian(z, start, target) -> (F, g, J (6, n_dec))``: exact gradients of
        :data:`GRADIENT_ROWS` (two reverse sweeps); ``evaluate_with_jacobian`` adds the envelope
      * ``vjp(z, start, target, seeds (6, k)) -> (F, g, rows (k, n_dec))``: seeds^T J
      * ``nominal(z, start, target) -> dict`` of the nominal flight with sensitivities
      * ``perturbed(z, start, target, P (2, M)) -> dict`` Monte-Carlo flights (M = evaluation.flights)
      * ``flight(z, start, target, p) -> dict`` one flight at parameters p, full states
    """

    def __init__(self, preset: Preset, *, use_cache: bool = True, compile: bool = True):
        self.structure = FlightStructure(preset)
        self.preset = preset
        key = self.structure.structure_key()
        t0 = time.perf_counter()
        libs = library_paths(key)
        fns: dict[str, ca.Function] | None = None
        mode = "virtual-machine"
        if compile and use_cache and all(library_intact(p) for p in libs.values()):
            try:
                fns = {name: ca.external(name, str(path)) for name, path in libs.items()}
                mode = "compiled-cached"
            except RuntimeError as exc:  # a truncated or foreign library: rebuild it
                log.warning("cached library in %s unusable (%s); rebuilding", cache_dir(), exc)
                fns = None
        if fns is None:
            sym = build_symbolic(self.structure)
            if compile and have_compiler():
                try:
                    libs = _compile(sym, key, cache_dir())
                    fns = {name: ca.external(name, str(path)) for name, path in libs.items()}
                    mode = "compiled-built"
                except (subprocess.SubprocessError, OSError, RuntimeError) as exc:
                    warnings.warn(f"C compilation failed ({exc}); using CasADi's virtual machine", stacklevel=2)
            elif compile:
                warnings.warn("no C compiler found; using CasADi's virtual machine (slower)", stacklevel=2)
            if fns is None:
                fns = sym.functions
                libs = {}
        self._fns = fns
        self.build = BuildInfo(key=key, mode=mode, seconds=time.perf_counter() - t0, libraries=libs)

    _names = ("objectives", "jac_sens", "jac_plain", "nominal", "perturbed", "flight")

    @property
    def n_dec(self) -> int:
        return self.structure.n_dec

    def objectives(self, z, start, target) -> tuple[np.ndarray, np.ndarray]:
        F, g, _ = self.evaluate(z, start, target)
        return F, g

    def evaluate(self, z, start, target) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F (3,), g (5,) and the largest normalised term of each envelope family (7,), -1 when off."""
        F, g, env = self._fns["objectives"](z, start, target)
        return np.asarray(F).ravel(), np.asarray(g).ravel(), np.asarray(env).ravel()

    def jacobian(self, z, start, target) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F (3,), g (5,) and the exact gradients of :data:`GRADIENT_ROWS` (6, n_dec)."""
        F, g, _, J = self.evaluate_with_jacobian(z, start, target)
        return F, g, J

    def evaluate_with_jacobian(self, z, start, target) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate`'s (F, g, envelope), the same numbers to the bit, and the exact gradients
        of :data:`GRADIENT_ROWS` (6, n_dec): what one optimiser iterate needs, in two calls."""
        F, g, env, Js = self._fns["jac_sens"](z, start, target)
        Jp = self._fns["jac_plain"](z, start, target)
        J = np.vstack([np.asarray(Js), np.asarray(Jp)])
        return np.asarray(F).ravel(), np.asarray(g).ravel(), np.asarray(env).ravel(), J

    def vjp(self, z, start, target, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F (3,), g (5,) and seeds^T J for seed columns (6, k) over :data:`GRADIENT_ROWS`: (k, n_dec)."""
        F, g, J = self.jacobian(z, start, target)
        return F, g, np.asarray(seeds, float).reshape(len(GRADIENT_ROWS), -1).T @ J

    def nominal(self, z, start, target) -> dict[str, np.ndarray]:
        out = self._fns["nominal"](z, start, target)
        names = ["Z", "U", "REF", "pi_norm", "theta_norm", "lambda_min", "F", "g", "S", "envelope"]
        res = {k: np.asarray(v) for k, v in zip(names, out, strict=True)}
        for k in ("pi_norm", "theta_norm", "lambda_min", "F", "g", "envelope"):
            res[k] = res[k].ravel()
        res["t"] = self.structure.times
        res["t_windows"] = np.arange(self.structure.n_windows) * self.preset.metrics.e2log_window_s
        return res

    def envelope(self, z, start, target) -> dict[str, float]:
        """Measured envelope of the nominal flight of z (:func:`cop_app.core.envelope.measure`)."""
        return envelope.measure(self.preset, self.nominal(z, start, target), self.structure.curve(z, start, target))

    def perturbed(self, z, start, target, P: np.ndarray) -> dict[str, np.ndarray]:
        mean_err, max_err, u_peak, z_end = self._fns["perturbed"](z, start, target, P)
        return {
            "mean_error": np.asarray(mean_err).ravel(),
            "max_error": np.asarray(max_err).ravel(),
            "u_peak": np.asarray(u_peak).ravel(),
            "z_end": np.asarray(z_end),
        }

    def flight(self, z, start, target, p) -> dict[str, np.ndarray]:
        Z, U, E = self._fns["flight"](z, start, target, p)
        return {"t": self.structure.times, "Z": np.asarray(Z), "U": np.asarray(U), "error": np.asarray(E).ravel()}


_CACHE: dict[str, CompiledFlight] = {}


def get_flight(preset: Preset) -> CompiledFlight:
    """The (process-wide memoised) compiled functions of a preset's structure."""
    key = FlightStructure(preset).structure_key()
    if key not in _CACHE:
        _CACHE[key] = CompiledFlight(preset)
    return _CACHE[key]
