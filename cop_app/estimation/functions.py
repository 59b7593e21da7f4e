"""The EKF's CasADi functions (RK4 step with exact Jacobians, measurement model) and their compiled
copies from the shared library cache (:mod:`cop_app.core.codegen`)."""

from __future__ import annotations

import functools
import hashlib
import json
import logging
from dataclasses import asdict
from pathlib import Path

import casadi as ca
import numpy as np

from cop_app.config import MODEL_VERSION, VehicleParams
from cop_app.core import codegen
from cop_app.core.model import NU, NX, dynamics, specific_force_body
from cop_app.estimation.error_state import NE, NXA, boxminus_symbolic, boxplus_symbolic

log = logging.getLogger(__name__)

_ESTIMATOR_VERSION = "cop-ekf-1"
"""Bumped whenever the generated EKF functions change; part of the compiled-library key."""


def _augmented_rhs(xa, u, p_ref: np.ndarray, vehicle: VehicleParams):
    """x_a_dot (15,) with scaled parameters theta = p / p_ref in x_a[13:15]."""
    p = xa[13:15] * ca.DM(p_ref)
    return ca.vertcat(dynamics(xa[0:NX], u, p, vehicle=vehicle), ca.DM.zeros(2, 1))


def _rk4(xa, u, h: float, p_ref: np.ndarray, vehicle: VehicleParams):
    k1 = _augmented_rhs(xa, u, p_ref, vehicle)
    k2 = _augmented_rhs(xa + h / 2 * k1, u, p_ref, vehicle)
    k3 = _augmented_rhs(xa + h / 2 * k2, u, p_ref, vehicle)
    k4 = _augmented_rhs(xa + h * k3, u, p_ref, vehicle)
    return xa + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _symbolic_functions(vehicle: VehicleParams, dt_s: float, substeps: int, p_ref: tuple[float, float]):
    """Step ``(xa[15], U[4M]) -> (xa_next[15] (q normalised), F[14,14], G[14,4M])`` and measurement
    ``(xa[15], dx[14], u[4]) -> (h[9], H[9,14], D[9,4])``, both with scaled parameters, dense outputs."""
    pr = np.asarray(p_ref)
    xa, U = ca.SX.sym("xa", NXA), ca.SX.sym("U", NU * substeps)
    dx, dU = ca.SX.sym("dx", NE), ca.SX.sym("dU", NU * substeps)

    def propagate(x0, inputs):
        x = x0
        for k in range(substeps):
            x = _rk4(x, inputs[NU * k : NU * (k + 1)], dt_s, pr, vehicle)
        return x

    x_nom = propagate(xa, U)
    err = boxminus_symbolic(propagate(boxplus_symbolic(xa, dx), U + dU), x_nom)
    zero = ca.DM.zeros(NE + NU * substeps, 1)
    jac = ca.densify(ca.substitute(ca.jacobian(err, ca.vertcat(dx, dU)), ca.vertcat(dx, dU), zero))
    x_next = ca.vertcat(x_nom[0:6], x_nom[6:10] / ca.norm_2(x_nom[6:10]), x_nom[10:15])
    step = ca.Function("ekf_step", [xa, U], [x_next, jac[:, :NE], jac[:, NE:]], ["xa", "U"], ["xa_next", "F", "G"])

    u = ca.SX.sym("u", NU)
    xp = boxplus_symbolic(xa, dx)
    h = ca.vertcat(xp[0:3], specific_force_body(u, xp[13:15] * ca.DM(pr), vehicle=vehicle), xp[10:13])
    H, D = ca.densify(ca.jacobian(h, dx)), ca.densify(ca.jacobian(h, u))
    meas = ca.Function("ekf_meas", [xa, dx, u], [h, H, D], ["xa", "dx", "u"], ["h", "H", "D"])
    return step, meas


def _source_hash() -> str:
    """Hash of the modules that shape the EKF's expression graph: an edit never reuses a stale library."""
    from cop_app.core import model
    from cop_app.estimation import error_state

    return codegen.source_hash([Path(__file__), Path(error_state.__file__), Path(model.__file__)])


def _library_key(vehicle: VehicleParams, dt_s: float, substeps: int, p_ref: tuple[float, float]) -> str:
    """Cache key of the compiled EKF: model and estimator versions, their source, the compiler flags
    (:func:`cop_app.core.codegen.compiler_flags`, as for the flight libraries), the vehicle and the time step."""
    blob = json.dumps(
        [
            MODEL_VERSION,
            _ESTIMATOR_VERSION,
            _source_hash(),
            codegen.compiler_flags(),
            asdict(vehicle),
            dt_s,
            substeps,
            p_ref,
        ],
        default=float,
    )
    return "ekf" + hashlib.sha256(blob.encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=16)
def ekf_functions(
    vehicle: VehicleParams, dt_s: float, substeps: int, p_ref: tuple[float, float], compiled: bool
) -> tuple[ca.Function, ca.Function, str]:
    """(step, meas, mode): compiled C from the on-disk cache (built once, about 1 s) when ``compiled``
    and a C compiler exist, else CasADi's virtual machine (the whole filter about 2x slower).

    The libraries are built, checksummed and verified by :func:`cop_app.core.codegen.load_libraries`,
    exactly like the flight libraries (same compiler flags, a SHA-256 sidecar checked before
    ``dlopen``, so a truncated file is rebuilt instead of killing the process with SIGBUS)."""
    if compiled:
        key = _library_key(vehicle, dt_s, substeps, p_ref)
        loaded = codegen.load_libraries(
            key, ("ekf_step", "ekf_meas"), lambda: _symbolic_functions(vehicle, dt_s, substeps, p_ref)
        )
        if loaded is not None:
            fns, mode = loaded
            return fns["ekf_step"], fns["ekf_meas"], mode
    step, meas = _symbolic_functions(vehicle, dt_s, substeps, p_ref)
    return step, meas, "virtual-machine"


class Mapped:
    """A CasADi function mapped over ``runs``, evaluated in place on C-ordered NumPy buffers.

    A (runs, n) C-ordered array is CasADi's column-major (n, runs) input; a matrix output (r, c)
    per run lands as its transpose in a (runs, c, r) array.
    """

    def __init__(self, fn: ca.Function, runs: int):
        mapped = fn.map(runs)
        self.args = [np.zeros((runs, fn.size1_in(i) * fn.size2_in(i))) for i in range(fn.n_in())]
        self.res = [np.zeros((runs, fn.size2_out(i), fn.size1_out(i))) for i in range(fn.n_out())]
        self._buf, self._eval = mapped.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        for a, x in zip(self.args, inputs, strict=True):
            a[...] = x
        self._eval()
        return self.res
