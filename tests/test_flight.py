"""Closed-loop flight and its exact sensitivities (cop_app.core.flight) against independent oracles.

Oracles: SciPy ``solve_ivp`` DOP853 of the same closed loop (NumPy right-hand side of
:mod:`cop_app.benchmark.reference`) and of the continuous sensitivity ODE
:math:`\\dot\\Pi = f_z \\Pi + f_p` (docs/DESIGN.md §5); central finite differences of whole flights in
(kf, km) for Pi and Theta, and of the objectives in the decision vector for the reverse-mode
gradients; the hover equilibrium; CasADi's virtual machine against the compiled library; the
compiled-library cache surviving a corrupt file.

Measured on the development machine (casadi 3.8.2, scipy 1.17.1), quoted next to each bound:
RK4 (dt = 10 ms) against DOP853 (rtol 1e-10, atol 1e-12), relative error of F_Pi:
4.8e-9 (demo, T = 6 s) and 1.1e-9 (paper, T = 20 s).
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp, trapezoid

from cop_app.benchmark import reference
from cop_app.core.controller import lee_control
from cop_app.core.flight import GRADIENT_ROWS, NZ, CompiledFlight, FlightStructure, _closed_loop, get_flight
from cop_app.core.model import NP, NU, NX, hover_input

SEEDS_ALL = np.eye(len(GRADIENT_ROWS))
"""Unit seeds of the 6 gradient rows (F_Pi, F_Theta, F_E2LOG, g_rotor, ||r(T) - target||^2, g_envelope)."""


# ----------------------------------------------------------------------------- helpers
def _random_decision(structure: FlightStructure, seed: int = 0) -> np.ndarray:
    """A seeded admissible z: interior way-points in half the box A, zero end offset."""
    preset = structure.preset
    rng = np.random.default_rng(seed)
    lo, hi = structure.layout.box(*preset.trajectory.box())
    return np.concatenate([rng.uniform(lo, hi) * 0.5, np.zeros(3)])


def _ends(preset) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(preset.trajectory.start, float), preset.trajectory.resolved_target()


def _reference_sample(curve, t: float) -> np.ndarray:
    """(10,) r_d, v_d, a_d, yaw_d at time t from the Bézier curve itself (not the flight's basis)."""
    pos, vel, acc = (curve.evaluate([t], k)[0] for k in range(3))
    return np.concatenate([pos[:3], vel[:3], acc[:3], pos[3:4]])


def _pi_from_s(S: np.ndarray) -> np.ndarray:
    """(NP, NZ, N+1) Pi[j, i, k] from the nominal's S (32, N+1): S[:, k] = [Pi[:, 0]; Pi[:, 1]]."""
    return S.reshape(NP, NZ, -1)


def _scipy_sensitivity(preset, curve, start) -> np.ndarray:
    """Pi (NP, NZ, N+1) of the continuous closed loop by DOP853, sampled on the RK4 grid.

    Integrates z (16) with Pi (16 x 2): Pi_dot = f_z Pi + f_p, f_z and f_p by ``ca.jacobian`` of
    the continuous closed-loop right-hand side at the plant parameter p = p_c (controller at p_c).
    """
    p_c = preset.vehicle.p_nominal
    z, ref, p, Pi = ca.SX.sym("z", NZ), ca.SX.sym("ref", 10), ca.SX.sym("p", NP), ca.SX.sym("Pi", NZ, NP)
    f, _ = _closed_loop(z, ref, p, ca.DM(p_c), preset)
    pi_dot = ca.jacobian(f, z) @ Pi + ca.jacobian(f, p)
    aug = ca.Function("sensitivity_ode", [z, Pi, ref, p], [ca.vertcat(f, ca.vec(pi_dot))])

    def rhs(t, y):
        Pi_t = y[NZ:].reshape(NP, NZ).T  # column-major vec of (16, 2)
        return np.asarray(aug(y[:NZ], Pi_t, _reference_sample(curve, t), p_c)).ravel()

    s = FlightStructure(preset)
    y0 = np.concatenate([reference.initial_state(start), np.zeros(NZ * NP)])
    sol = solve_ivp(
        rhs, (0.0, preset.trajectory.duration_s), y0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=s.times
    )
    assert sol.success, sol.message
    return sol.y[NZ:].reshape(NP, NZ, -1)


def _f_pi_from(Pi: np.ndarray, p_c: np.ndarray, t: np.ndarray) -> float:
    """F_Pi = trapezoid of ||Pi_r diag(p_c)||_F (position rows, relative scaling)."""
    scaled = Pi[:, 0:3, :] * p_c[:, None, None]
    return float(trapezoid(np.sqrt((scaled**2).sum(axis=(0, 1))), t))


def _fd_flights(flight: CompiledFlight, z, start, target, rel_step: float = 1e-4):
    """Central differences of whole flights in kf and km: (dZ/dp_j, dU/dp_j) for j = 0, 1 (raw units)."""
    p_c = flight.preset.vehicle.p_nominal
    out = []
    for j in range(NP):
        dp = np.zeros(NP)
        dp[j] = rel_step * p_c[j]
        plus, minus = flight.flight(z, start, target, p_c + dp), flight.flight(z, start, target, p_c - dp)
        out.append(((plus["Z"] - minus["Z"]) / (2 * dp[j]), (plus["U"] - minus["U"]) / (2 * dp[j])))
    return out


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def demo_fine_preset(demo_preset):
    """The demo at the paper's 10 ms step."""
    return demo_preset.with_changes(integrator={"dt_s": 0.01})


@pytest.fixture(scope="module")
def demo_fine_vm(demo_fine_preset):
    return CompiledFlight(demo_fine_preset, compile=False)


@pytest.fixture(scope="module")
def demo_vm(demo_preset):
    return CompiledFlight(demo_preset, compile=False)


@pytest.fixture(scope="module")
def paper_vm(paper_preset):
    """The paper preset on CasADi's virtual machine: no 20 s compilation in the default tier."""
    return CompiledFlight(paper_preset, compile=False)


@pytest.fixture(scope="module")
def paper_compiled(paper_preset):
    return get_flight(paper_preset)


# ----------------------------------------------------------------------------- 1. RK4 vs DOP853
STATE_BOUNDS = {  # max |RK4 - DOP853| at dt = 10 ms; measured demo / paper in the comments
    "position m": (slice(0, 3), 1e-7),  # 1.5e-8 / 5.3e-9
    "velocity m/s": (slice(3, 6), 1e-6),  # 2.0e-7 / 8.8e-8
    "quaternion": (slice(6, 10), 2e-6),  # 4.1e-7 / 2.0e-7
    "omega rad/s": (slice(10, 13), 3e-4),  # 4.8e-5 / 2.4e-5 (the fast attitude loop)
    "integrator m s": (slice(13, 16), 1e-7),  # 7.0e-9 / 1.2e-9
}


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(("demo_fine_preset", "demo_fine_vm"), id="demo-T6-dt10ms-vm"),
        pytest.param(("paper_preset", "paper_compiled"), id="paper-T20-dt10ms-compiled", marks=pytest.mark.slow),
    ],
)
def test_rk4_flight_and_f_pi_match_dop853(case, request):
    """States and F_Pi of the fixed-step RK4 flight against a tight DOP853 reference.

    The states come from the NumPy closed loop of :mod:`cop_app.benchmark.reference`; Pi from the
    continuous sensitivity ODE. RK4 is 4th order: halving dt on the demo cut the F_Pi error
    16.5-fold (7.9e-8 at 20 ms, 4.8e-9 at 10 ms).
    """
    preset, flight = (request.getfixturevalue(name) for name in case)
    s = flight.structure
    z = _random_decision(s)
    start, target = _ends(preset)
    curve = s.curve(z, start, target)
    p_c = preset.vehicle.p_nominal
    nom = flight.nominal(z, start, target)

    sol = reference.simulate_scipy(preset, curve, p_c, t_eval=s.times, start=start)
    assert sol.success, sol.message
    for name, (rows, bound) in STATE_BOUNDS.items():
        err = np.max(np.abs(sol.y[rows] - nom["Z"][rows]))
        assert err < bound, f"{name}: max |RK4 - DOP853| = {err:.2e} >= {bound:.0e}"

    Pi_ref = _scipy_sensitivity(preset, curve, start)
    Pi_rk4 = _pi_from_s(nom["S"])
    # layout of S and the position rows of Pi, per parameter column, relative to the column's size
    # (measured on the demo: 8.4e-8 for kf, 1.8e-7 for km)
    for j in range(NP):
        scale = np.max(np.abs(Pi_ref[j, 0:3]))
        err = np.max(np.abs(Pi_rk4[j, 0:3] - Pi_ref[j, 0:3])) / scale
        assert err < 1e-6, f"Pi_r column {j}: relative error {err:.2e}"
    F_pi_ref = _f_pi_from(Pi_ref, p_c, s.times)
    rel = abs(nom["F"][0] - F_pi_ref) / F_pi_ref
    assert rel < 1e-8, f"F_Pi: RK4 {nom['F'][0]!r} vs DOP853 {F_pi_ref!r}, relative error {rel:.2e}"


# ----------------------------------------------------------------------------- 2. Pi, Theta vs FD
def test_pi_and_theta_match_finite_differences_of_whole_flights(demo_flight, demo_preset):
    """Discrete sensitivities against central differences of flights at p_c (1 +- 1e-4 e_j).

    Measured: Pi 3e-8 (kf) and 1e-8 (km) relative to each column's largest entry.
    """
    s = demo_flight.structure
    z = _random_decision(s)
    start, target = _ends(demo_preset)
    p_c, v, N = demo_preset.vehicle.p_nominal, demo_preset.vehicle, s.n_steps
    nom = demo_flight.nominal(z, start, target)
    Pi = _pi_from_s(nom["S"])
    fd = _fd_flights(demo_flight, z, start, target)

    # Theta_k = c_z(z_k, ref_k) Pi_k with the controller's Jacobian, built here independently
    x_s, xi_s, ref_s = ca.SX.sym("x", NX), ca.SX.sym("xi", 3), ca.SX.sym("ref", 10)
    u_s, _ = lee_control(x_s, xi_s, ref_s, ca.DM(p_c), vehicle=v, gains=demo_preset.controller)
    c_z = ca.Function("c_z", [x_s, xi_s, ref_s], [ca.jacobian(u_s, ca.vertcat(x_s, xi_s))]).map(N + 1)
    C = np.asarray(c_z(nom["Z"][:NX], nom["Z"][NX:], nom["REF"])).reshape(NU, N + 1, NZ).transpose(1, 0, 2)
    Theta = np.einsum("kun,jnk->juk", C, Pi)  # (NP, NU, N+1)

    for j, (dZ, dU) in enumerate(fd):
        err = np.max(np.abs(Pi[j] - dZ)) / np.max(np.abs(dZ))
        assert err < 1e-5, f"Pi column {j}: relative error {err:.2e} against finite differences"
        # the flight's last input column repeats the previous one; the nominal's is u(z_N)
        err = np.max(np.abs(Theta[j, :, :N] - dU[:, :N])) / np.max(np.abs(dU[:, :N]))
        assert err < 1e-5, f"Theta column {j}: relative error {err:.2e} against finite differences"

    # the compiled norms (relative scaling D = diag(p_c)) and the objectives built on them
    pi_fd = np.sqrt(sum((dZ[0:3] * p_c[j]) ** 2 for j, (dZ, _) in enumerate(fd)).sum(axis=0))
    th_fd = np.sqrt(sum((dU * p_c[j]) ** 2 for j, (_, dU) in enumerate(fd)).sum(axis=0))
    np.testing.assert_allclose(nom["pi_norm"], pi_fd, rtol=1e-5, atol=1e-5 * pi_fd.max())
    np.testing.assert_allclose(nom["theta_norm"][:N], th_fd[:N], rtol=1e-5, atol=1e-5 * th_fd.max())
    th_exact = np.sqrt(((Theta * p_c[:, None, None]) ** 2).sum(axis=(0, 1)))
    np.testing.assert_allclose(nom["theta_norm"], th_exact, rtol=1e-9, atol=1e-12 * th_exact.max())
    assert nom["F"][0] == pytest.approx(trapezoid(pi_fd, s.times), rel=1e-5)
    assert nom["F"][1] == pytest.approx(trapezoid(th_exact, s.times), rel=1e-9)


# ----------------------------------------------------------------------------- 3. gradients vs FD
def _vjp_jacobian(flight: CompiledFlight, z, start, target) -> np.ndarray:
    """(6, n_dec) gradient rows from the vector-Jacobian product with unit seeds, 3 columns per call."""
    rows = [flight.vjp(z, start, target, SEEDS_ALL[:, i : i + 3])[2] for i in range(0, len(GRADIENT_ROWS), 3)]
    return np.vstack(rows)


def test_objective_and_constraint_gradients_match_central_differences(demo_flight, demo_preset):
    """The gradient rows by reverse mode against central differences of ``objectives``, step 1e-4:
    F_Pi, F_Theta, F_E2LOG, the rotor KS, ||r(T) - target||^2 (from g's end offsets) and the
    envelope KS.

    Measured (norm-wise, per row): 5.5e-10, 6.6e-10, 1.1e-9, 5.0e-8, 9.7e-10, 8.6e-11 at a step of
    1e-4 (the way-point entries are O(1) m, m/s, m/s^2). The rotor aggregate (KS, beta = 200) is
    truncation-limited: its error falls as h^2 (8e-7 at 4e-4, 6e-10 at 1e-5).
    """
    s = demo_flight.structure
    z = _random_decision(s, seed=1)
    start, target = _ends(demo_preset)
    F0, g0 = demo_flight.objectives(z, start, target)
    J = _vjp_jacobian(demo_flight, z, start, target)
    assert J.shape == (6, s.n_dec)

    def rows_of(F, g):
        return np.concatenate([F, [g[0], g[1:4] @ g[1:4], g[4]]])

    h = 1e-4
    fd = np.empty_like(J)
    for i in range(s.n_dec):
        e = np.zeros(s.n_dec)
        e[i] = h
        Fp, gp = demo_flight.objectives(z + e, start, target)
        Fm, gm = demo_flight.objectives(z - e, start, target)
        fd[:, i] = (rows_of(Fp, gp) - rows_of(Fm, gm)) / (2 * h)
    for k, name in enumerate(GRADIENT_ROWS):
        assert np.linalg.norm(J[k]) > 0, f"{name}: zero gradient"
        err = np.linalg.norm(J[k] - fd[k]) / np.linalg.norm(J[k])
        assert err < 1e-6, f"{name}: gradient relative error {err:.2e} against central differences"

    # the vjp's own F, g are the objectives' to the bit (one forward pass gives both: the optimiser
    # records them in place of a separate evaluation); a mixed seed is the same combination of rows
    w = np.random.default_rng(7).normal(size=(6, 2))
    F, g, rows = demo_flight.vjp(z, start, target, w)
    np.testing.assert_array_equal(F, F0)
    np.testing.assert_array_equal(g, g0)
    np.testing.assert_allclose(rows, w.T @ J, rtol=1e-9, atol=1e-12 * np.abs(w.T @ J).max())


# ----------------------------------------------------------------------------- 4. tracking bounds
NOMINAL_MEAN_ERROR_BOUND_M = 0.03  # measured 0.0190 m (seed 0); seeds 1-3: 0.0217, 0.0108, 0.0184
PERTURBED_MAX_ERROR_BOUND_M = 0.6  # measured 0.445 m (kf -30 %), 0.229 m (kf +30 %)
PERTURBED_MEAN_ERROR_BOUND_M = 0.25  # measured 0.161 m (kf -30 %), 0.086 m (kf +30 %)


def test_paper_trajectory_tracks_and_stays_stable_at_30_percent_off(paper_vm, paper_preset):
    """Positional mean integral error (1/T) int ||r - r_d|| dt, nominal and with kf, km off by 30 %.

    The error is recomputed here from the flight's states and the Bézier curve itself.
    """
    s = paper_vm.structure
    z = _random_decision(s, seed=0)
    start, target = _ends(paper_preset)
    p_c, T = paper_preset.vehicle.p_nominal, paper_preset.trajectory.duration_s
    r_d = s.curve(z, start, target).evaluate(s.times, 0)[:, 0:3].T
    factors = [(1.0, 1.0), (1.3, 1.3), (1.3, 0.7), (0.7, 1.3), (0.7, 0.7)]

    P = np.tile(p_c[:, None], (1, paper_preset.evaluation.flights))
    P[:, : len(factors)] = p_c[:, None] * np.array(factors).T
    mc = paper_vm.perturbed(z, start, target, P)

    for m, factor in enumerate(factors):
        fl = paper_vm.flight(z, start, target, p_c * np.array(factor))
        assert np.all(np.isfinite(fl["Z"])) and np.all(np.isfinite(fl["U"])), f"p = p_c x {factor}: NaN/inf"
        err = np.linalg.norm(fl["Z"][0:3] - r_d, axis=0)
        mean_err = trapezoid(err, s.times) / T
        np.testing.assert_allclose(fl["error"], err, atol=1e-12)
        assert mc["mean_error"][m] == pytest.approx(mean_err, rel=1e-10)
        assert mc["max_error"][m] == pytest.approx(err.max(), rel=1e-10)
        if factor == (1.0, 1.0):
            assert mean_err < NOMINAL_MEAN_ERROR_BOUND_M, f"nominal mean error {mean_err:.4f} m"
        else:
            assert err.max() < PERTURBED_MAX_ERROR_BOUND_M, f"p = p_c x {factor}: max error {err.max():.3f} m"
            assert mean_err < PERTURBED_MEAN_ERROR_BOUND_M, f"p = p_c x {factor}: mean error {mean_err:.3f} m"
    # the unperturbed Monte-Carlo columns are the nominal flight
    np.testing.assert_allclose(mc["mean_error"][len(factors) :], mc["mean_error"][0], rtol=1e-14)


# ----------------------------------------------------------------------------- 5. hover
@pytest.mark.parametrize("start", [(0.0, 0.0, 0.0, 0.0), (1.0, -2.0, 0.5, 0.7)], ids=["origin", "offset-yawed"])
def test_hover_trajectory_stays_exactly_at_hover(demo_flight, demo_preset, start):
    """All way-points at the start and target = start: constant states, hover input, zero end error.

    Measured: state drift 2e-15, input 5e-15 relative. With equal rotor speeds there is no yaw
    torque, so km is unobservable and F_E2LOG = -lambda_min = 0 (measured 3e-26).
    """
    s = demo_flight.structure
    start = np.asarray(start)
    W = np.zeros(s.layout.waypoint_shape)
    W[:, :, 0] = start
    z = np.concatenate([s.layout.pack(W), np.zeros(3)])
    nom = demo_flight.nominal(z, start, start)
    Z = nom["Z"]
    np.testing.assert_allclose(Z[:, 0], reference.initial_state(start), atol=1e-15)
    assert np.max(np.abs(Z - Z[:, :1])) < 1e-12
    np.testing.assert_allclose(nom["U"], np.tile(hover_input(demo_preset.vehicle)[:, None], Z.shape[1]), rtol=1e-12)
    np.testing.assert_allclose(nom["g"][1:4], 0.0, atol=1e-12)
    assert abs(nom["F"][2]) < 1e-9
    fl = demo_flight.flight(z, start, start, demo_preset.vehicle.p_nominal)
    assert np.max(np.abs(fl["Z"] - Z[:, :1])) < 1e-12
    assert np.max(fl["error"]) < 1e-12


# ----------------------------------------------------------------------------- 6. compiled vs VM
def test_compiled_library_matches_virtual_machine(demo_flight, demo_vm, demo_preset):
    assert demo_vm.build.mode == "virtual-machine" and not demo_vm.build.libraries
    assert demo_flight.build.mode.startswith("compiled-")
    s = demo_flight.structure
    start, target = _ends(demo_preset)
    for seed in (0, 3):
        z = _random_decision(s, seed=seed)
        for a, b in zip(demo_flight.objectives(z, start, target), demo_vm.objectives(z, start, target), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
        nc, nv = demo_flight.nominal(z, start, target), demo_vm.nominal(z, start, target)
        for key in ("Z", "U", "S", "pi_norm", "theta_norm", "lambda_min"):
            np.testing.assert_allclose(nc[key], nv[key], rtol=1e-9, atol=1e-9 * np.abs(nv[key]).max(), err_msg=key)
    np.testing.assert_allclose(
        _vjp_jacobian(demo_flight, z, start, target), _vjp_jacobian(demo_vm, z, start, target), rtol=1e-8, atol=1e-12
    )


# ----------------------------------------------------------------------------- 7. library cache
def test_second_instance_loads_the_cached_library(demo_flight, demo_preset):
    again = CompiledFlight(demo_preset)
    assert again.build.mode == "compiled-cached"
    assert again.build.libraries == demo_flight.build.libraries and again.build.key == demo_flight.build.key
    z = _random_decision(again.structure)
    start, target = _ends(demo_preset)
    np.testing.assert_array_equal(again.objectives(z, start, target)[0], demo_flight.objectives(z, start, target)[0])


def _plant_cache(directory, libraries: dict, old_key: str, new_key: str, victim: str, content) -> dict:
    """Copy every library with its checksum sidecar into a fresh cache under ``new_key``,
    ``content(bytes)`` for the victim, whose sidecar is the checksum *of the planted bytes*: the
    checksum check passes, so the case reaches the loader (``casadi.external``) and its fallback.

    The structure key may depend on the build flags, so the copies are renamed to the key the
    loader will look for. Returns the planted paths by function name.
    """
    planted = {}
    for name, path in libraries.items():
        data = path.read_bytes()
        planted[name] = directory / path.name.replace(old_key, new_key)
        written = content(data) if name == victim else data
        planted[name].write_bytes(written)
        planted[name].with_suffix(".sha256").write_text(hashlib.sha256(written).hexdigest())
    return planted


def test_garbage_cached_library_is_rebuilt(demo_flight, demo_preset, tmp_path, monkeypatch):
    """A fresh cache holding valid copies of all libraries but one garbage file (last in load
    order, so the others load first) is rebuilt, and the rebuilt libraries then load from the cache.

    The fresh directory keeps the process from ever having loaded the garbage path (the dynamic
    loader hands back an already loaded library by path without reading the file again);
    -O0 makes the build about 4x faster.
    """
    monkeypatch.setenv("COP_STUDIO_CACHE", str(tmp_path))
    monkeypatch.setenv("COP_STUDIO_CFLAGS", "-O0")
    good = demo_flight.build.libraries
    assert set(good) == set(CompiledFlight._names)
    victim = CompiledFlight._names[-1]
    key = FlightStructure(demo_preset).structure_key()
    planted = _plant_cache(tmp_path, good, demo_flight.build.key, key, victim, lambda data: b"garbage" * 500)

    rebuilt = CompiledFlight(demo_preset)
    assert rebuilt.build.key == key and rebuilt.build.mode == "compiled-built"
    assert rebuilt.build.libraries == planted
    assert rebuilt.build.libraries[victim].read_bytes()[:4] == b"\x7fELF"
    z = _random_decision(rebuilt.structure)
    start, target = _ends(demo_preset)
    p_c = demo_preset.vehicle.p_nominal
    for a, b in zip(rebuilt.objectives(z, start, target), demo_flight.objectives(z, start, target), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)  # -O0 vs the default -O3 -march=native (FMA)
    np.testing.assert_allclose(
        rebuilt.flight(z, start, target, p_c)["Z"], demo_flight.flight(z, start, target, p_c)["Z"], atol=1e-12
    )
    assert CompiledFlight(demo_preset).build.mode == "compiled-cached"


_REBUILD_SCRIPT = textwrap.dedent(
    """
    from cop_app.config import load_preset
    from cop_app.core.flight import CompiledFlight
    first = CompiledFlight(load_preset("demo"))
    second = CompiledFlight(load_preset("demo"))
    print(first.build.mode, second.build.mode)
    """
)


def _rebuild_in_new_process(cache: os.PathLike, **env) -> subprocess.CompletedProcess:
    """Two CompiledFlight(demo) in a fresh interpreter on ``cache``; prints both build modes."""
    env = {**os.environ, "COP_STUDIO_CACHE": str(cache), **env}
    return subprocess.run(
        [sys.executable, "-c", _REBUILD_SCRIPT], env=env, capture_output=True, text=True, timeout=600, check=False
    )


_TRUNCATED_SCRIPT = textwrap.dedent(
    """
    import os, sys
    from pathlib import Path
    from cop_app.config import load_preset
    from cop_app.core.flight import CompiledFlight, FlightStructure
    preset = load_preset("demo")
    build = CompiledFlight(preset).build  # valid libraries of this interpreter's code
    good = build.libraries
    victim = max(good, key=lambda n: good[n].stat().st_size)
    fresh = Path(sys.argv[1])
    os.environ["COP_STUDIO_CACHE"] = str(fresh)
    os.environ["COP_STUDIO_CFLAGS"] = "-O0"
    key = FlightStructure(preset).structure_key()
    for name, path in good.items():
        data = path.read_bytes()
        copy = fresh / path.name.replace(build.key, key)
        copy.write_bytes(data[: len(data) // 2] if name == victim else data)
        # every sidecar as built: the victim's no longer matches its truncated bytes
        copy.with_suffix(".sha256").write_text(path.with_suffix(".sha256").read_text())
    first = CompiledFlight(preset).build
    assert first.libraries[victim] == fresh / good[victim].name.replace(build.key, key), first.libraries
    print(first.mode, CompiledFlight(preset).build.mode, flush=True)
    """
)


def test_truncated_cached_library_is_rebuilt_not_crashing(demo_flight, tmp_path):
    """A half-length copy of a valid library (ELF header intact) in a fresh cache, beside the
    sidecar written when it was built, is rebuilt: the checksum check catches it before ``dlopen``
    (loading it would kill the process with SIGBUS: measured for 33-99 % truncations).

    Everything runs in a new interpreter, so that a crash of the loader fails this test, not the
    session; it copies the libraries its own code loads from the session cache (built by
    ``demo_flight``) and truncates the largest.
    """
    env = {**os.environ, "COP_STUDIO_CACHE": str(demo_flight.build.libraries["objectives"].parent)}
    proc = subprocess.run(
        [sys.executable, "-c", _TRUNCATED_SCRIPT, str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode != -signal.SIGBUS, "a truncated library was loaded unchecked (SIGBUS)"
    assert proc.returncode == 0, f"return code {proc.returncode}: {proc.stderr[-2000:]}"
    assert proc.stdout.split() == ["compiled-built", "compiled-cached"], proc.stdout + proc.stderr


@pytest.mark.slow
def test_garbage_cached_library_is_rebuilt_in_a_new_process(demo_preset, tmp_path, monkeypatch):
    """Build (default flags), overwrite a library with garbage, then a new process rebuilds it.

    Two full builds. The garbage replaces the file (new inode), so this process's mapping of the
    library stays valid; a new process, unlike this one, cannot be handed the loaded library by path.
    """
    monkeypatch.setenv("COP_STUDIO_CACHE", str(tmp_path))
    built = CompiledFlight(demo_preset)
    assert built.build.mode == "compiled-built"
    garbage = tmp_path / "garbage.tmp"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    libraries = built.build.libraries
    os.replace(garbage, libraries[max(libraries, key=lambda n: libraries[n].stat().st_size)])

    proc = _rebuild_in_new_process(tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["compiled-built", "compiled-cached"], proc.stdout + proc.stderr
    assert all(p.read_bytes()[:4] == b"\x7fELF" for p in built.build.libraries.values())
