"""One job of the dashboard's worker pool: what it runs, what it reports, and the manager's records of it.

:class:`JobSpec` is what a caller hands to :class:`~cop_app.app.jobs.JobManager` (a top-level
worker function, its arguments, and the callbacks its results go to); :class:`JobEvent` is what
the manager reports about a kind's state (:class:`~cop_app.vocabulary.JobState`). :class:`Job`
(a started job, a slot's or a sweep item's, :mod:`cop_app.app.background_sweep`) and
:class:`Request` (a request waiting in its kind's slot) are the manager's own bookkeeping.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from cop_app.vocabulary import JobState

if TYPE_CHECKING:
    from cop_app.app.background_sweep import Sweep, SweepItem


@dataclass
class JobSpec:
    """One job: a top-level worker function, its arguments, and where its results go.

    ``fn(*args, cancel=..., emit=..., **kwargs)`` runs in a worker; ``on_message(msg)`` receives
    every message it emits (for the dashboard's workers a :data:`~cop_app.app.messages.WorkerMessage`), ``on_done(result)`` its return value, ``on_error(text)`` a failure
    (exception in the worker, or a worker process that died). Callbacks run in the server.
    """

    fn: Callable[..., Any]
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)
    label: str = ""
    on_message: Callable[[Any], None] | None = None
    on_done: Callable[[Any], None] | None = None
    on_error: Callable[[str], None] | None = None


@dataclass
class JobEvent:
    """A change of a job kind's state, for status displays (:class:`~cop_app.vocabulary.JobState`):
    queued, started, done, failed, cancelled (also a waiting request dropped by Cancel), superseded
    (replaced by a newer request), pool-replaced (after a crash)."""

    kind: str
    what: JobState
    job_id: int | None = None
    label: str = ""
    message: str = ""

    def __post_init__(self) -> None:
        self.what = JobState(self.what)


@dataclass
class Job:
    """A started job: its kind, spec, cancel event (a Manager Event), future and the pool it runs in.

    ``finished`` (under ``lock``) is set when its completion callbacks run, after which no message
    of it is relayed any more. ``sweep``, ``item`` and ``preempted`` are set for a sweep item's job.
    """

    job_id: int
    kind: str
    spec: JobSpec
    cancel_event: Any
    future: Future | None = None
    executor: ProcessPoolExecutor | None = None
    finished: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)
    started_at: float = field(default_factory=time.monotonic)
    sweep: Sweep | None = None
    """The :class:`~cop_app.app.background_sweep.Sweep` a sweep item's job belongs to."""
    item: SweepItem | None = None
    preempted: bool = False


@dataclass
class Request:
    """A request waiting in its kind's slot: built (``build()``) once ``due`` (monotonic s) passed."""

    build: Callable[[], JobSpec | None]
    due: float
    label: str
