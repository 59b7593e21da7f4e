"""What crosses the process boundary between the dashboard's workers and its server.

A worker (:mod:`cop_app.app.workers`) calls ``emit(message)`` with one of the frozen dataclasses
below while it runs; the job manager (:mod:`cop_app.app.jobs`) relays it unchanged to the job's
``on_message``, which dispatches on its type. One definition serves both sides, so a renamed or
added field fails at once instead of shifting a tuple's positions.

:class:`Trajectory` is the server's typed view of a trajectory payload (the dict that
:func:`cop_app.app.workers.trajectory_payload` returns and the store keeps as blob
``traj-<name>``). Each one gets a :attr:`~Trajectory.serial` unique in this process when it is
made, which is what the drawing code keys its redraw caches on (an ``id()`` of a dict that was
replaced can be reused by the next one).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields

import numpy as np

_serials = itertools.count(1)


def next_serial() -> int:
    """A number never handed out before in this process (redraw cache keys)."""
    return next(_serials)


@dataclass(frozen=True)
class Progress:
    """An optimiser's progress: ``evaluation`` objective evaluations so far (-1: the stage ended)."""

    stage: str
    """A pipeline stage name, or ``"point"``."""
    evaluation: int
    cost: float
    """The cost being minimised at that evaluation [–]."""

    @property
    def done(self) -> bool:
        return self.evaluation == -1


@dataclass(frozen=True)
class StageFinished:
    """A pipeline stage finished in the worker (``StageResult.to_payload()``)."""

    name: str
    payload: dict


@dataclass(frozen=True)
class TrajectoryReady:
    """The trajectory payload of ``name`` (:func:`cop_app.app.workers.trajectory_payload`)."""

    name: str
    payload: dict


@dataclass(frozen=True)
class EvaluationStarted:
    """The worker began evaluating ``name`` (tracking flights and EKF runs)."""

    name: str


@dataclass(frozen=True)
class EvaluationReady:
    """The ``evaluation.summary`` payload of ``name``."""

    name: str
    payload: dict


WorkerMessage = Progress | StageFinished | TrajectoryReady | EvaluationStarted | EvaluationReady
"""Every message a dashboard worker emits."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One trajectory as the 3-D view draws it: the nominal closed-loop flight and a few perturbed ones.

    Shapes: N+1 samples, W E2LOG windows, K perturbed flights.
    """

    t: np.ndarray
    """(N+1,) time [s]."""
    r: np.ndarray
    """(N+1, 3) position of the nominal closed loop [m]."""
    q_wxyz: np.ndarray
    """(N+1, 4) attitude, body→world quaternion."""
    r_ref: np.ndarray
    """(N+1, 3) reference position [m]."""
    pi_norm: np.ndarray
    """(N+1,) ‖Π_r D‖_F [m]: position sensitivity per unit relative parameter change."""
    lambda_min: np.ndarray
    """(W,) λ_min of each E2LOG window's Gramian [–]."""
    t_windows: np.ndarray
    """(W,) start of each window [s]."""
    F: np.ndarray
    """(3,) objectives of the nominal flight."""
    mc_r: np.ndarray
    """(K, N+1, 3) positions of the perturbed flights [m]."""
    mc_delta: np.ndarray
    """(K, 2) relative perturbation of (k_f, k_m) of each flight [–]."""
    mc_level: float
    """The level the perturbations were drawn at [–] (the preset's largest evaluation level)."""
    serial: int = field(default_factory=next_serial, compare=False)
    """Unique in this process: the key of redraw caches."""

    @classmethod
    def from_payload(cls, payload: dict) -> Trajectory:
        """The typed view of a trajectory payload dict (missing keys raise ``KeyError``)."""
        values = {f.name: payload[f.name] for f in fields(cls) if f.name != "serial"}
        values = {k: (float(v) if k == "mc_level" else np.asarray(v, dtype=float)) for k, v in values.items()}
        return cls(**values)

    def to_payload(self) -> dict:
        """The plain dict the store keeps (the inverse of :meth:`from_payload`)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "serial"}
