r"""The approximated Pareto front: a simplex grid of weights, nearest points, reference points, hypervolume, CSV.

Headless core of the live front (issue 13): what the dashboard's background sweep and
``cop-app front`` compute, and how a point of the computed set is found or scored. Nothing here
runs an optimisation or touches a process; :func:`reference_goal` builds the :class:`Goal` that
the optimiser minimises for a reference point.

**Weight grid.** The simplex lattice of step :math:`h = 1/m`:
:math:`W_h = \{(i, j, k)/m : i + j + k = m\}`, :math:`(m + 1)(m + 2)/2` vectors (step 1/4: 15).
The sweep visits it *nearest-first* from the slider's weights (Euclidean distance on the simplex).

**Reference point (achievement scalarising function).** Wierzbicki (1980), "The use of reference
objectives in multiobjective optimization", and Miettinen (1999), *Nonlinear Multiobjective
Optimization*, Sec. 3.5 (Part II): for an aspiration level :math:`q` per objective

.. math::
    s(F; q) = \max_i \lambda_i (F_i - q_i) + \rho \sum_j c_j (F_j - q_j), \qquad
    \lambda_i = \frac{w_i}{F_i^N - F_i^O}

i.e. the augmented Tchebycheff utility of :mod:`cop_app.planning.tchebycheff` with the reference point
:math:`q` in place of the utopia :math:`F^O` and *signed* differences (no absolute value: a point
better than the aspiration in every objective scores negative, and the minimiser is Pareto
optimal whether :math:`q` is attainable or not). :math:`c_j = 1/(F_j^N - F_j^O)` with
``normalised`` (COP Studio's default, README deviation 4) else 1. For :math:`\rho \to 0` the
minimiser is where the ray :math:`q + t\,d`, :math:`d_i = 1/\lambda_i`, meets the front. With
equal weights the direction is the utopia-nadir diagonal in normalised objectives.

**Hypervolume** of the computed set in normalised objectives
:math:`\hat F_i = (F_i - F_i^O)/(F_i^N - F_i^O)` (utopia 0, nadir 1) with the reference point
:data:`HV_REFERENCE` in every coordinate, computed exactly by ``moocore`` (López-Ibáñez et al.);
only feasible points count. It never decreases as points are added (tests).

**Front CSV**: one row per computed point (:data:`CSV_COLUMNS`), with the problem key, utopia and
nadir in ``#`` comment lines; :func:`read_front_csv` reads it back.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from cop_app.config import PresetError
from cop_app.planning import tchebycheff as tch
from cop_app.planning.optimize import STATUS_OK

DEFAULT_STEP = 0.25
"""Grid step of the default sweep: 15 weight vectors."""
STEP_CHOICES = (0.5, 1 / 3, 0.25, 0.2, 0.125, 0.1)
"""Densities offered in the dashboard: 6, 10, 15, 21, 45 and 66 points."""
MAX_DIVISIONS = 20
"""Finest grid (step 1/20: 231 points)."""
HV_REFERENCE = 1.1
"""Reference point of the hypervolume in normalised objectives (nadir = 1), each coordinate."""
WEIGHT_TOL = 1e-6
"""Two weight vectors closer than this (max norm) are the same grid point."""
FEASIBLE_STATUSES = STATUS_OK
"""Optimiser statuses of a usable point (:data:`cop_app.planning.optimize.STATUS_OK`)."""


# ------------------------------------------------------------------------------- weight grid
def divisions(step: float, name: str = "step") -> int:
    """m = 1/step for a step that divides 1 (e.g. 0.25 -> 4); else :class:`PresetError`."""
    if isinstance(step, bool) or not isinstance(step, int | float) or not math.isfinite(step) or step <= 0:
        raise PresetError(f"{name}: {step!r} must be a number in (0, 1] dividing 1, e.g. 0.25")
    m = round(1.0 / step)
    if m < 1 or m > MAX_DIVISIONS or abs(m * step - 1.0) > 1e-6:
        raise PresetError(
            f"{name}: {step!r} must be 1/m for an integer m in [1, {MAX_DIVISIONS}] (e.g. 0.5, 0.25, 0.1)"
        )
    return int(m)


def simplex_grid(step: float = DEFAULT_STEP) -> np.ndarray:
    """(K, 3) weight vectors (i, j, k)/m with i + j + k = m, in lexicographic order of (i, j)."""
    m = divisions(step)
    rows = [(i / m, j / m, (m - i - j) / m) for i in range(m, -1, -1) for j in range(m - i, -1, -1)]
    return np.asarray(rows, dtype=float)


def nearest_first(grid: np.ndarray, weights) -> list[int]:
    """Indices of ``grid`` (K, 3) ordered by distance to ``weights`` (3,); ties keep grid order."""
    d = np.linalg.norm(np.asarray(grid, float) - np.asarray(weights, float)[None, :], axis=1)
    return [int(i) for i in np.argsort(np.round(d, 12), kind="stable")]


def same_weights(a, b, tol: float = WEIGHT_TOL) -> bool:
    """Whether two weight vectors are the same grid point (max-norm distance below ``tol``)."""
    if a is None or b is None:
        return False
    return bool(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))) <= tol)


# ------------------------------------------------------------------------------- computed points
@dataclass(frozen=True)
class FrontPoint:
    """One computed point of the front, as the sweep, the panels and the CSV see it.

    Attributes:
        name: trajectory name (``point-<id>``, or a stage name ``sis``, ``cop``, ...).
        weights: (3,) w of its utility (``None``: not a weighted point, e.g. INIT).
        rho: ρ of its utility (``None`` for single-objective stages).
        F: (3,) F_Π [m s], F_Θ [(rev/s)² s], F_E2LOG [-] (the package's units).
        U: the utility the optimiser minimised, at F.
        status: the optimiser's status (``converged``, ``infeasible``, ...).
        point_id: the store's id of a user or sweep point.
        origin: ``"sweep"``, ``"user"``, ``"reference"`` or ``"stage"``.
        reference: (3,) aspiration levels of a reference-point point.
        message: the optimiser's message (names the violated constraint of an infeasible point).
        medians: evaluation medians by column name (``tracking_median_m@0.01``, ...), when evaluated.
        envelope: the measured flight envelope of its nominal flight (``OptimizationResult.envelope``:
            ``tracking_error_max_m``, ``box_margin_m``, ``speed_max_m_s``, ...; empty for old results).
    """

    name: str
    weights: tuple[float, ...] | None
    rho: float | None
    F: tuple[float, ...]
    U: float
    status: str
    point_id: int | None = None
    origin: str = "user"
    reference: tuple[float, ...] | None = None
    message: str = ""
    medians: dict[str, float] = field(default_factory=dict)
    envelope: dict[str, float] = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        """Whether the point may be offered as a result (a usable optimiser status, finite F)."""
        return self.status in FEASIBLE_STATUSES and bool(np.all(np.isfinite(self.F)))


def point_from_payload(payload: dict, name: str | None = None) -> FrontPoint:
    """A :class:`FrontPoint` from a stored point payload (``StageResult.to_payload()`` + ``"id"``)."""
    res = payload["result"]
    pid = payload.get("id")
    front = payload.get("front") or {}
    ref = payload.get("reference")
    origin = "reference" if ref is not None else front.get("origin", "user")
    w = payload.get("weights")
    return FrontPoint(
        name=name or (f"point-{pid}" if pid is not None else str(payload.get("name", ""))),
        weights=None if w is None else tuple(float(v) for v in w),
        rho=None if payload.get("rho") is None else float(payload["rho"]),
        F=tuple(float(v) for v in np.asarray(res["F"], float)),
        U=float(res["U"]),
        status=str(res["status"]),
        point_id=None if pid is None else int(pid),
        origin=origin,
        reference=None if ref is None else tuple(float(v) for v in ref),
        message=str(res.get("message", "")),
        envelope={str(k): float(v) for k, v in (res.get("envelope") or {}).items()},
    )


def evaluation_medians(summary: dict | None) -> dict[str, float]:
    """Medians of an ``evaluation.summary`` payload: tracking error per level [m], EKF relative std.

    Keys ``tracking_median_m@<level>`` (median over the perturbed flights of the integral position
    error norm), ``kf_rel_std_median`` and ``km_rel_std_median`` (median over the EKF runs of the
    final relative standard deviation).
    """
    if not summary:
        return {}
    out: dict[str, float] = {}
    for level, tr in (summary.get("tracking") or {}).items():
        errors = np.asarray(tr.get("errors", []), float)
        errors = errors[np.isfinite(errors)]
        out[f"tracking_median_m@{level}"] = float(np.median(errors)) if errors.size else math.nan
    est = summary.get("estimation") or {}
    std = np.asarray(est.get("relative_std", []), float).reshape(-1, 2) if est else np.zeros((0, 2))
    for j, pname in enumerate(("kf", "km")):
        col = std[:, j][np.isfinite(std[:, j])] if std.size else np.zeros(0)
        out[f"{pname}_rel_std_median"] = float(np.median(col)) if col.size else math.nan
    return out


def nearest_point(points: Sequence[FrontPoint], weights, rho: float | None = None) -> FrontPoint | None:
    """The feasible computed point whose weights are nearest to ``weights`` (Euclidean on the simplex).

    Ties go to the nearest ρ in log10 (when ``rho`` is given), then to the lowest utility.
    Infeasible points and points without weights are never returned.
    """
    w = np.asarray(weights, float)
    best, best_key = None, None
    for p in points:
        if p.weights is None or not p.feasible:
            continue
        d = float(np.round(np.linalg.norm(np.asarray(p.weights) - w), 12))
        dr = 0.0 if rho is None or p.rho is None else abs(math.log10(p.rho) - math.log10(rho))
        key = (d, round(dr, 12), p.U)
        if best_key is None or key < best_key:
            best, best_key = p, key
    return best


def covered(points: Iterable[FrontPoint], weights, rho: float) -> bool:
    """Whether a point with these weights and ρ is computed already (feasible or not, never cancelled)."""
    for p in points:
        if p.status == "cancelled" or p.rho is None or p.reference is not None:
            continue
        if same_weights(p.weights, weights) and abs(p.rho - rho) <= 1e-9 * max(1.0, abs(rho)):
            return True
    return False


# ------------------------------------------------------------------------------- reference point
def achievement(F, reference, utopia, nadir, weights=(1 / 3, 1 / 3, 1 / 3), rho: float = 1e-4, normalised=True):
    """The achievement scalarising function s(F; q) (module docstring; Wierzbicki 1980).

    Args:
        F: (n,) objective values.
        reference: (n,) aspiration levels q, in the objectives' units.
        utopia, nadir: (n,) F^O and F^N (set the scales λ and c).
        weights: (n,) w, non-negative.
        rho: augmentation coefficient.
        normalised: c_j = 1/|F^N_j - F^O_j| (else 1).

    Returns:
        s, a float (negative when F is better than q in every objective).
    """
    F, q = np.asarray(F, float), np.asarray(reference, float)
    lam = tch.scales(weights, utopia, nadir)
    c = _augmentation_n(utopia, nadir, normalised)
    d = F - q
    return float(np.max(lam * d) + rho * np.sum(c * d))


def _augmentation_n(utopia, nadir, normalised: bool) -> np.ndarray:
    return 1.0 / tch.objective_ranges(utopia, nadir) if normalised else np.ones(len(np.asarray(utopia)))


def validate_reference(reference, utopia, nadir, name: str = "reference") -> np.ndarray:
    """(3,) aspiration levels, finite and within [utopia - span, nadir + span] per objective."""
    try:
        q = np.asarray(reference, dtype=float).ravel()
    except (TypeError, ValueError):
        raise PresetError(f"{name}: expected 3 numbers, got {reference!r}") from None
    if q.shape != (3,) or not np.all(np.isfinite(q)):
        raise PresetError(f"{name}: expected 3 finite numbers (F_Pi, F_Theta, F_E2LOG), got {reference!r}")
    O, N = np.asarray(utopia, float), np.asarray(nadir, float)
    span = tch.objective_ranges(O, N)
    lo, hi = np.minimum(O, N) - span, np.maximum(O, N) + span
    for i, label in enumerate(("F_Pi", "F_Theta", "F_E2LOG")):
        if not lo[i] <= q[i] <= hi[i]:
            raise PresetError(
                f"{name}: {label} = {q[i]:.6g} is outside [{lo[i]:.6g}, {hi[i]:.6g}] (utopia-nadir ± span)"
            )
    return q


def reference_goal(reference, utopia, nadir, rho: float, normalised: bool = True, weights=(1 / 3, 1 / 3, 1 / 3)):
    """The :class:`cop_app.planning.optimize.Goal` of kind ``"achievement"`` minimising s(F; q)."""
    from cop_app.planning.optimize import Goal

    return Goal(
        "achievement",
        weights=tuple(float(v) for v in weights),
        utopia=tuple(float(v) for v in utopia),
        nadir=tuple(float(v) for v in nadir),
        rho=float(rho),
        normalised=bool(normalised),
        reference=tuple(float(v) for v in reference),
    )


def best_for_reference(points: Sequence[FrontPoint], reference, utopia, nadir, rho: float, normalised=True):
    """The feasible computed point with the lowest s(F; q): the warm start of a reference point."""
    ok = [p for p in points if p.feasible]
    if not ok:
        return None
    return min(ok, key=lambda p: achievement(p.F, reference, utopia, nadir, rho=rho, normalised=normalised))


# ------------------------------------------------------------------------------- hypervolume
def normalise(F, utopia, nadir) -> np.ndarray:
    """(n, 3) objectives scaled so that utopia is 0 and nadir 1."""
    F = np.asarray(F, float).reshape(-1, 3)
    O = np.asarray(utopia, float)
    return (F - O) / tch.objective_ranges(O, nadir)


def hypervolume(F, utopia, nadir, reference: float = HV_REFERENCE) -> float:
    """Hypervolume dominated by the rows of F (n, 3) in normalised objectives, up to ``reference``.

    Non-finite rows are ignored; points beyond the reference contribute nothing. Exact (moocore's
    3-D algorithm). 0.0 for no point.
    """
    import moocore

    X = normalise(F, utopia, nadir)
    X = X[np.all(np.isfinite(X), axis=1)]
    X = X[np.all(X < reference, axis=1)]
    if not len(X):
        return 0.0
    return float(moocore.hypervolume(X, ref=np.full(3, float(reference))))


def front_hypervolume(points: Sequence[FrontPoint], utopia, nadir) -> float:
    """:func:`hypervolume` of the feasible points."""
    F = [p.F for p in points if p.feasible]
    return hypervolume(np.asarray(F, float).reshape(-1, 3), utopia, nadir)


# ------------------------------------------------------------------------------- CSV
CSV_COLUMNS = (
    "point_id",
    "name",
    "origin",
    "w_Pi",
    "w_Theta",
    "w_E2LOG",
    "rho",
    "ref_F_Pi",
    "ref_F_Theta",
    "ref_F_E2LOG",
    "F_Pi",
    "F_Theta",
    "F_E2LOG",
    "U",
    "status",
    "feasible",
    "message",
)
"""Fixed columns of the front CSV; the measured envelope (``env_<key>``) and the evaluation medians
(``tracking_median_m@<level>``, ...) follow."""
ENVELOPE_PREFIX = "env_"


def _cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, bool):
        return "1" if x else "0"
    if isinstance(x, float):
        return "" if math.isnan(x) else repr(x)
    return str(x)


def write_front_csv(points: Sequence[FrontPoint], *, problem_key: str = "", utopia=None, nadir=None) -> str:
    """The front as CSV text (floats in full precision; empty cell = not applicable / not evaluated)."""
    median_cols = sorted({k for p in points for k in p.medians})
    env_cols = sorted({k for p in points for k in p.envelope})
    buf = io.StringIO()
    buf.write(f"# COP Studio front; problem {problem_key}\n")
    if utopia is not None:
        buf.write("# utopia " + " ".join(repr(float(v)) for v in utopia) + "\n")
    if nadir is not None:
        buf.write("# nadir " + " ".join(repr(float(v)) for v in nadir) + "\n")
    if utopia is not None and nadir is not None:
        buf.write(
            f"# hypervolume {front_hypervolume(points, utopia, nadir)!r} (normalised, reference {HV_REFERENCE})\n"
        )
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*CSV_COLUMNS, *(ENVELOPE_PREFIX + k for k in env_cols), *median_cols])
    for p in points:
        weights = p.weights if p.weights is not None else (None, None, None)
        ref = p.reference if p.reference is not None else (None, None, None)
        row = [
            p.point_id,
            p.name,
            p.origin,
            *[None if v is None else float(v) for v in weights],
            None if p.rho is None else float(p.rho),
            *[None if v is None else float(v) for v in ref],
            *[float(v) for v in p.F],
            float(p.U),
            p.status,
            p.feasible,
            p.message,
        ]
        row += [p.envelope.get(k) for k in env_cols] + [p.medians.get(k) for k in median_cols]
        w.writerow([_cell(v) for v in row])
    return buf.getvalue()


@dataclass(frozen=True)
class FrontTable:
    """A front CSV read back: its points and its header."""

    points: list[FrontPoint]
    problem_key: str
    utopia: np.ndarray | None
    nadir: np.ndarray | None


def read_front_csv(text: str) -> FrontTable:
    """Parse :func:`write_front_csv` output; raises ValueError naming the bad line."""
    key, utopia, nadir, body = _front_header(text.splitlines())
    reader = csv.DictReader(body)
    missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise ValueError(f"front CSV: missing columns {missing}")
    points = []
    for n, row in enumerate(reader, start=2):
        try:
            points.append(_front_point(row))
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"front CSV: bad data row {n}: {exc}") from None
    return FrontTable(points, key, utopia, nadir)


def _front_header(lines: list[str]) -> tuple[str, np.ndarray | None, np.ndarray | None, list[str]]:
    """(problem key, utopia (3,), nadir (3,), the CSV lines) of a front file's ``#`` comment lines."""
    key, utopia, nadir = "", None, None
    body = []
    for line in lines:
        if line.startswith("#"):
            parts = line[1:].strip().split()
            if line.startswith("# COP Studio front; problem"):
                key = line.split("problem", 1)[1].strip()
            elif parts and parts[0] in ("utopia", "nadir"):
                vals = np.asarray([float(v) for v in parts[1:4]])
                utopia, nadir = (vals, nadir) if parts[0] == "utopia" else (utopia, vals)
            continue
        body.append(line)
    return key, utopia, nadir, body


def _optional_float(s: str) -> float | None:
    return None if s == "" else float(s)


def _front_point(row: dict[str, str]) -> FrontPoint:
    """One data row: the point's columns, then its evaluation medians and envelope margins (extra columns)."""
    num = _optional_float
    w = [num(row[c]) for c in ("w_Pi", "w_Theta", "w_E2LOG")]
    ref = [num(row[c]) for c in ("ref_F_Pi", "ref_F_Theta", "ref_F_E2LOG")]
    extra = {k: v for k, v in row.items() if k not in CSV_COLUMNS}
    medians = {k: (math.nan if v == "" else float(v)) for k, v in extra.items() if not k.startswith(ENVELOPE_PREFIX)}
    env = {k[len(ENVELOPE_PREFIX) :]: float(v) for k, v in extra.items() if k.startswith(ENVELOPE_PREFIX) and v != ""}
    return FrontPoint(
        name=row["name"],
        weights=None if w[0] is None else cast("tuple[float, ...]", tuple(w)),
        rho=num(row["rho"]),
        F=tuple(float(row[c]) for c in ("F_Pi", "F_Theta", "F_E2LOG")),
        U=float(row["U"]),
        status=row["status"],
        point_id=None if row["point_id"] == "" else int(row["point_id"]),
        origin=row["origin"],
        reference=None if ref[0] is None else cast("tuple[float, ...]", tuple(ref)),
        message=row["message"],
        medians=medians,
        envelope=env,
    )
