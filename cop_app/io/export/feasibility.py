"""Whether a vehicle can fly an exported trajectory: each limit's value, margin and where it peaks."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cop_app.config import Preset
from cop_app.io.export.options import ExportOptions
from cop_app.io.export.trajectory import ExportedTrajectory, exported_trajectory


# ----------------------------------------------------------------------------------------------- feasibility
@dataclass(frozen=True)
class LimitCheck:
    """One limit of the feasibility report.

    Attributes:
        name: the limit's key (``speed_max_m_s``, ``thrust_max_n``, ``z_min_m``, ...).
        value: the worst value over the reference and the nominal flight (max for an upper, min for a lower limit).
        limit: the limit, or None when it is off (then ``ok`` is True).
        kind: ``"max"`` (value must not exceed the limit) or ``"min"`` (must not fall below).
        unit: the unit of value and limit.
        t_s: time of the worst value [s] (exported time axis).
        where: ``"reference"`` or ``"flight"``: which of the two reaches the worst value.
    """

    name: str
    value: float
    limit: float | None
    kind: str
    unit: str
    t_s: float
    where: str

    @property
    def margin(self) -> float | None:
        """Distance to the limit in its unit, positive inside (None when the limit is off)."""
        if self.limit is None:
            return None
        return self.limit - self.value if self.kind == "max" else self.value - self.limit

    @property
    def ok(self) -> bool:
        return self.margin is None or self.margin >= 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "value": self.value,
            "limit": self.limit,
            "kind": self.kind,
            "unit": self.unit,
            "margin": self.margin,
            "ok": self.ok,
            "t_s": self.t_s,
            "where": self.where,
        }


@dataclass(frozen=True)
class FeasibilityReport:
    """Whether a vehicle can fly an exported trajectory: one :class:`LimitCheck` per limit.

    Attributes:
        checks: the limits in a fixed order (speed, acceleration, thrust max/min, rotor speed max/min, tilt,
            body rates xy and z, lowest z).
        vehicle: the airframe's name.
        timescale: the time scale the trajectory was checked at; offset_m: (3,) its offset [m].
    """

    checks: tuple[LimitCheck, ...]
    vehicle: str
    timescale: float = 1.0
    offset_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    notes: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def status(self) -> str:
        """``"feasible"`` or ``"infeasible"``."""
        return "feasible" if self.ok else "infeasible"

    @property
    def violations(self) -> list[str]:
        """One line per violated limit, e.g. ``"speed_max_m_s: 2.31 m/s > 1.5 m/s at t = 3.20 s (reference)"``."""
        out = []
        for c in self.checks:
            if not c.ok:
                sign = ">" if c.kind == "max" else "<"
                out.append(
                    f"{c.name}: {c.value:.4g} {c.unit} {sign} {c.limit:.4g} {c.unit} at t = {c.t_s:.2f} s ({c.where})"
                )
        return out

    def check(self, name: str) -> LimitCheck:
        """The check of one limit by name."""
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "vehicle": self.vehicle,
            "timescale": self.timescale,
            "offset_m": list(self.offset_m),
            "checks": [c.to_dict() for c in self.checks],
            "notes": list(self.notes),
        }

    def to_text(self) -> str:
        """A fixed-width table: limit, value, limit, margin, ok, where."""
        rows = [("limit", "value", "allowed", "margin", "ok", "worst at")]
        for c in self.checks:
            bound = "off" if c.limit is None else ("<= " if c.kind == "max" else ">= ") + f"{c.limit:.4g}"
            margin = "" if c.margin is None else f"{c.margin:+.4g}"
            rows.append(
                (
                    c.name,
                    f"{c.value:.4g} {c.unit}",
                    bound,
                    margin,
                    "yes" if c.ok else "NO",
                    f"t = {c.t_s:.2f} s {c.where}",
                )
            )
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        head = (
            f"feasibility for {self.vehicle} (timescale {self.timescale:g}, offset "
            f"{', '.join(f'{v:g}' for v in self.offset_m)} m): {self.status.upper()}"
        )
        return "\n".join([head, *lines, *self.notes])


def _worst(kind: str, t: np.ndarray, **series: np.ndarray) -> tuple[float, float, str]:
    best = None
    for where, values in series.items():
        values = np.asarray(values, dtype=float)
        finite = np.where(np.isfinite(values), values, np.inf if kind == "max" else -np.inf)
        k = int(np.argmax(finite) if kind == "max" else np.argmin(finite))
        value = float(values[k])
        if not np.isfinite(value):  # a singular flatness sample (free fall): infinitely bad
            value = math.inf if kind == "max" else -math.inf
        if best is None or (value > best[0] if kind == "max" else value < best[0]):
            best = (value, float(t[k]), where)
    return best


def feasibility_of(preset: Preset, traj: ExportedTrajectory, floor_z_m: float | None = None) -> FeasibilityReport:
    """:func:`feasibility_report` of already computed samples (see there)."""
    if floor_z_m is None:
        floor_z_m = preset.trajectory.box_position_low[2] + float(traj.offset_m[2])
    checks = []
    for name, kind, limit, unit, series in _limit_rows(preset, traj, floor_z_m):
        value, t_worst, where = _worst(kind, traj.t_s, **series)
        checks.append(LimitCheck(name, value, None if limit is None else float(limit), kind, unit, t_worst, where))
    notes = []
    if np.any(traj.flat.singular):
        notes.append(f"note: the reference is in free fall (zero thrust) at {int(np.sum(traj.flat.singular))} samples")
    return FeasibilityReport(
        checks=tuple(checks),
        vehicle=preset.vehicle.airframe,
        timescale=traj.timescale,
        offset_m=tuple(float(x) for x in traj.offset_m),
        notes=tuple(notes),
    )


def _flight_series(preset: Preset, traj: ExportedTrajectory) -> dict[str, np.ndarray]:
    """The nominal flight's speed [m/s], collective thrust [N], acceleration [m/s^2] and tilt [deg]
    per sample, from its states and rotor speeds."""
    v, X, rotor = preset.vehicle, traj.flight_states, traj.rotor_speed_rev_s
    thrust = v.kf * np.sum(np.sign(rotor) * rotor**2, axis=1)
    q = X[:, 3:7] / np.linalg.norm(X[:, 3:7], axis=1)[:, None]
    qw, qx, qy, qz = q.T
    Re3 = np.column_stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx**2 + qy**2)])
    return {
        "speed": np.linalg.norm(X[:, 7:10], axis=1),
        "thrust": thrust,
        "acceleration": np.linalg.norm((thrust / v.mass_kg)[:, None] * Re3 - [0.0, 0.0, v.gravity_m_s2], axis=1),
        "tilt": np.degrees(np.arccos(np.clip(Re3[:, 2], -1.0, 1.0))),
    }


def _limit_rows(preset: Preset, traj: ExportedTrajectory, floor_z_m: float) -> list[tuple]:
    """(name, kind, limit or None, unit, {"reference"|"flight": per-sample values}) per limit, in the
    report's order."""
    env, v = preset.envelope, preset.vehicle
    ref, flat, X, rotor = traj.reference, traj.flat, traj.flight_states, traj.rotor_speed_rev_s
    fl = _flight_series(preset, traj)
    both = {
        "speed": {"reference": np.linalg.norm(ref[:, 4:7], axis=1), "flight": fl["speed"]},
        "acceleration": {"reference": np.linalg.norm(ref[:, 8:11], axis=1), "flight": fl["acceleration"]},
        "thrust": {"reference": flat.thrust_n, "flight": fl["thrust"]},
        "tilt": {"reference": np.degrees(flat.tilt_rad), "flight": fl["tilt"]},
        "rate_xy": {
            "reference": np.linalg.norm(flat.omega_body[:, :2], axis=1),
            "flight": np.linalg.norm(X[:, 10:12], axis=1),
        },
        "rate_z": {"reference": np.abs(flat.omega_body[:, 2]), "flight": np.abs(X[:, 12])},
        "z": {"reference": ref[:, 2], "flight": X[:, 2]},
    }
    return [
        ("speed_max_m_s", "max", env.speed_max_m_s, "m/s", both["speed"]),
        ("acceleration_max_m_s2", "max", env.acceleration_max_m_s2, "m/s^2", both["acceleration"]),
        ("thrust_max_n", "max", 4.0 * v.kf * v.rotor_speed_max_rev_s**2, "N", both["thrust"]),
        ("thrust_min_n", "min", 4.0 * v.kf * v.rotor_speed_min_rev_s**2, "N", both["thrust"]),
        ("rotor_speed_max_rev_s", "max", v.rotor_speed_max_rev_s, "rev/s", {"flight": np.max(rotor, axis=1)}),
        ("rotor_speed_min_rev_s", "min", v.rotor_speed_min_rev_s, "rev/s", {"flight": np.min(rotor, axis=1)}),
        ("tilt_max_deg", "max", env.tilt_max_deg, "deg", both["tilt"]),
        ("body_rate_xy_max_rad_s", "max", env.body_rate_xy_max_rad_s, "rad/s", both["rate_xy"]),
        ("yaw_rate_max_rad_s", "max", env.yaw_rate_max_rad_s, "rad/s", both["rate_z"]),
        ("z_min_m", "min", floor_z_m, "m", both["z"]),
    ]


def feasibility_report(
    preset: Preset,
    z: ArrayLike,
    start: ArrayLike,
    target: ArrayLike,
    *,
    options: ExportOptions | None = None,
) -> FeasibilityReport:
    r"""Whether the preset's vehicle can fly the exported trajectory (a pure function of its inputs).

    Checks the exported reference (exact curve and its flatness attitude, body rates and thrust) and its nominal
    closed-loop flight at every sample of ``options.rate_hz``, after the offset and time scale of ``options``:

    * ``speed_max_m_s``, ``acceleration_max_m_s2``, ``tilt_max_deg``, ``body_rate_xy_max_rad_s`` (norm of the
      roll and pitch rates), ``yaw_rate_max_rad_s``: the preset's ``[envelope]`` (a limit switched off there is
      reported with ``limit = None``);
    * ``thrust_max_n`` / ``thrust_min_n``: collective thrust against :math:`4 k_f \omega_{max}^2` and
      :math:`4 k_f \omega_{min}^2`; ``rotor_speed_max_rev_s`` / ``rotor_speed_min_rev_s``: the flight's rotors;
    * ``z_min_m``: the lowest z against ``options.floor_z_m`` (default: the box's low z plus the offset).

    Returns:
        :class:`FeasibilityReport` (``status``, ``checks`` with value / limit / margin / ok, ``to_text()``).
    """
    options = options or ExportOptions()
    traj = exported_trajectory(preset, z, start, target, options)
    return feasibility_of(preset, traj, options.floor_z_m)
