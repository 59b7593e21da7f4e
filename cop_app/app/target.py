"""The custom target as the user types it: four text fields, their units, their validation.

A target is ``(x, y, z [m], yaw [rad])``; each field must be a finite number inside the preset's
admissible box (``trajectory.box_position_low/high``). :func:`parse_target` names the first bad
field and its allowed range in a one-line error, which the *Problem* panel shows as typed.
"""

from __future__ import annotations

import numpy as np

TARGET_FIELDS = ("x", "y", "z", "yaw")
TARGET_UNITS = ("m", "m", "m", "rad")


def parse_target(texts, box_low, box_high) -> tuple[np.ndarray | None, str]:
    """The target typed in the four fields (x, y, z [m], yaw [rad]), validated against the box.

    Returns ``(target (4,), "")``, or ``(None, error)`` with a one-line error naming the first bad
    field and its allowed range (an empty field, text that is not a number, a value outside the
    admissible box).
    """
    values = []
    for i, (axis, unit, text) in enumerate(zip(TARGET_FIELDS, TARGET_UNITS, texts, strict=True)):
        lo, hi = float(box_low[i]), float(box_high[i])
        allowed = f"allowed [{lo:g}, {hi:g}] {unit}"
        raw = str(text).strip()
        if not raw:
            return None, f"target {axis}: empty; enter a number, {allowed}"
        try:
            v = float(raw)
        except ValueError:
            return None, f"target {axis}: {raw!r} is not a number; {allowed}"
        if not np.isfinite(v):
            return None, f"target {axis}: {raw!r} is not a finite number; {allowed}"
        if not lo <= v <= hi:
            return None, f"target {axis}: {v:g} {unit} is outside the admissible box, {allowed}"
        values.append(v)
    return np.asarray(values, dtype=float), ""
