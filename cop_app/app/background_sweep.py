"""The background sweep of the job manager: a queue of items run whenever the foreground is idle.

A sweep (:meth:`SweepScheduling.start_sweep`) is a queue of :class:`SweepItem` (e.g. the weight
grid of the Pareto front) run up to ``parallel`` at a time whenever no *foreground* job
(``preempted_by``: by default ``plan`` and ``point``) runs or waits. A foreground request pre-empts
it: the running sweep items are cancelled and go back to the head of the queue, and the sweep
resumes once the foreground is idle. Cancel stops it. A worker that dies takes only the items that
were in the broken pool: each goes back to the queue (at most ``max_attempts`` starts per item,
then it is reported lost), and the sweep continues on the new pool. :class:`SweepStatus` is its
progress (delivered and lost keys, pre-emptions, final state).

:class:`SweepScheduling` is the sweep's part of :class:`~cop_app.app.jobs.JobManager` (a mixin:
it runs under the manager's condition ``_cond`` and starts its jobs with the manager's
``_start_locked``, ``_run_callbacks``, ``_emit``/``_emit_later``/``_flush_events`` and
``_foreground_busy_locked``). Its ``*_locked`` methods expect the caller to hold ``_cond``.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from cop_app.app.job import Job, JobEvent, JobSpec
from cop_app.vocabulary import JobState

log = logging.getLogger(__name__)


@dataclass
class SweepItem:
    """One unit of a background sweep: ``key`` names it (e.g. a grid index), ``build()`` returns its
    :class:`JobSpec` when it starts (``None``: nothing left to do, e.g. computed meanwhile)."""

    key: Any
    build: Callable[[], JobSpec | None]
    attempts: int = 0


@dataclass
class SweepStatus:
    """Progress of a background sweep (a snapshot; ``keys`` in the order they were delivered)."""

    label: str
    total: int
    waiting: int
    running: int
    delivered: list = field(default_factory=list)
    """Keys whose job finished and whose callbacks ran (or that had nothing to do), in order."""
    lost: list = field(default_factory=list)
    """Keys given up after ``max_attempts`` crashed starts, or whose build failed."""
    preemptions: int = 0
    state: str = "running"
    """running, done, cancelled, replaced."""

    @property
    def finished(self) -> bool:
        return self.state != "running"


@dataclass
class Sweep:
    """A running sweep: the waiting items, its limits and status, and the items running now."""

    items: collections.deque
    parallel: int
    preempted_by: tuple[str, ...]
    max_attempts: int
    status: SweepStatus
    on_finished: Callable[[SweepStatus], None] | None
    running: dict = field(default_factory=dict)
    """job id -> (SweepItem, Job)."""
    starting: int = 0
    finished_called: bool = False


class SweepScheduling:
    """The background sweep of :class:`~cop_app.app.jobs.JobManager` (see the module docstring).

    What the host class provides is declared here: its attributes, and (for the type checker) the
    methods the sweep calls.
    """

    workers: int
    _cond: threading.Condition
    _closed: bool
    _sweep: Sweep | None
    """The running sweep (``None``: none)."""
    _finished_sweeps: list[Sweep]
    """Finished sweeps whose ``on_finished`` is still to be called (outside the condition)."""
    last_sweep: SweepStatus | None
    """Status of the latest background sweep (running or finished)."""

    if TYPE_CHECKING:

        def _start_locked(self, kind: str, spec: JobSpec) -> Job | None: ...

        def _run_callbacks(self, job: Job, future: Future, exc: BaseException | None) -> None: ...

        def _emit(self, event: JobEvent) -> None: ...

        def _emit_later(self, event: JobEvent) -> None: ...

        def _flush_events(self) -> None: ...

        def _foreground_busy_locked(self, kinds: tuple[str, ...]) -> bool: ...

    def start_sweep(
        self,
        items,
        *,
        parallel: int | None = None,
        preempted_by: tuple[str, ...] = ("plan", "point"),
        max_attempts: int = 2,
        label: str = "sweep",
        on_finished: Callable[[SweepStatus], None] | None = None,
    ) -> SweepStatus:
        """Start a background sweep over ``items`` (:class:`SweepItem`, run in the given order).

        Replaces a running sweep (its running items are cancelled). ``parallel`` items run at once
        (default: every worker). ``on_finished(status)`` runs in the dispatcher once every item is
        delivered or lost, or the sweep was cancelled. Returns the live :class:`SweepStatus`.
        """
        items = list(items)
        status = SweepStatus(label=label, total=len(items), waiting=len(items), running=0)
        with self._cond:
            if self._closed:
                raise RuntimeError("the job manager is shut down")
            if self._sweep is not None:
                self._stop_sweep_locked("replaced")
            self._sweep = Sweep(
                collections.deque(items),
                max(1, int(parallel or self.workers)),
                tuple(preempted_by),
                max(1, int(max_attempts)),
                status,
                on_finished,
            )
            self.last_sweep = status
            self._emit_later(JobEvent("sweep", JobState.QUEUED, label=label, message=f"{len(items)} items"))
            self._check_sweep_finished_locked(self._sweep)  # nothing to do: done at once
            self._cond.notify_all()
        self._flush_events()
        self._run_sweep_finished()
        return status

    def reorder_sweep(self, keys) -> None:
        """Put the waiting sweep items in the order of ``keys`` (keys not listed keep their order, after)."""
        with self._cond:
            sweep = self._sweep
            if sweep is None:
                return
            rank = {k: i for i, k in enumerate(keys)}
            ordered = sorted(enumerate(sweep.items), key=lambda t: (rank.get(t[1].key, len(rank)), t[0]))
            sweep.items = collections.deque(item for _, item in ordered)

    def sweep_status(self) -> SweepStatus | None:
        """A snapshot of the latest sweep's status (``None``: no sweep yet)."""
        with self._cond:
            st = self.last_sweep
            if st is None:
                return None
            if self._sweep is not None and self._sweep.status is st:
                st.waiting, st.running = len(self._sweep.items), len(self._sweep.running) + self._sweep.starting
            return dataclasses.replace(st, delivered=list(st.delivered), lost=list(st.lost))

    def _preempt_sweep_locked(self, kind: str) -> None:
        """A foreground request of ``kind``: cancel the sweep's running items (they are requeued)."""
        sweep = self._sweep
        if sweep is None or kind not in sweep.preempted_by or not sweep.running:
            return
        for _item, job in sweep.running.values():
            if not job.preempted:
                job.preempted = True
                sweep.status.preemptions += 1
                try:
                    job.cancel_event.set()
                except (OSError, EOFError, BrokenPipeError) as exc:  # pragma: no cover - manager gone
                    log.warning("could not pre-empt sweep job %s: %s", job.job_id, exc)
        self._emit_later(JobEvent("sweep", JobState.PREEMPTED, label=sweep.status.label, message=f"by {kind}"))

    def _stop_sweep_locked(self, state: str) -> None:
        sweep = self._sweep
        self._sweep = None
        sweep.items.clear()
        sweep.status.state = state
        sweep.status.waiting = 0
        for _item, job in sweep.running.values():
            try:
                job.cancel_event.set()
            except (OSError, EOFError, BrokenPipeError):  # pragma: no cover
                pass
        self._emit_later(JobEvent("sweep", JobState.CANCELLED, label=sweep.status.label, message=state))
        self._check_sweep_finished_locked(sweep)

    def _sweep_can_start_locked(self) -> bool:
        sweep = self._sweep
        return bool(
            sweep is not None
            and sweep.items
            and len(sweep.running) + sweep.starting < sweep.parallel
            and not self._foreground_busy_locked(sweep.preempted_by)
        )

    def _start_sweep_items(self) -> None:
        """Start waiting sweep items while there is room and no foreground job (dispatcher thread)."""
        while True:
            with self._cond:
                if self._closed or not self._sweep_can_start_locked():
                    break
                sweep = self._sweep
                item = sweep.items.popleft()
                sweep.starting += 1
            spec = None
            try:
                spec = item.build()
            except Exception as exc:  # noqa: BLE001 - a bad item is reported, the sweep goes on
                log.exception("building sweep item %r failed", item.key)
                with self._cond:
                    sweep.status.lost.append(item.key)
                self._emit(
                    JobEvent("sweep", JobState.FAILED, label=f"{item.key}", message=f"{type(exc).__name__}: {exc}")
                )
            with self._cond:
                sweep.starting -= 1
                if spec is None:
                    if item.key not in sweep.status.lost:
                        sweep.status.delivered.append(item.key)
                elif self._sweep is sweep and self._foreground_busy_locked(sweep.preempted_by):
                    sweep.items.appendleft(item)  # a user request came while it was built: it goes first
                elif self._sweep is sweep and not self._closed:
                    job = self._start_locked("sweep", spec)
                    if job is not None:
                        job.sweep, job.item = sweep, item
                        item.attempts += 1
                        sweep.running[job.job_id] = (item, job)
                    else:
                        sweep.items.appendleft(item)
                self._check_sweep_finished_locked(sweep)
            self._flush_events()
            self._run_sweep_finished()

    def _check_sweep_finished_locked(self, sweep: Sweep) -> None:
        if sweep.items or sweep.running or sweep.starting:
            return
        if self._sweep is sweep:
            self._sweep = None
            sweep.status.state = "done"
            sweep.status.waiting = sweep.status.running = 0
            self._emit_later(
                JobEvent(
                    "sweep",
                    JobState.DONE,
                    label=sweep.status.label,
                    message=f"{len(sweep.status.delivered)} of {sweep.status.total} delivered",
                )
            )
        if sweep.on_finished is not None and not sweep.finished_called:
            sweep.finished_called = True
            self._finished_sweeps.append(sweep)

    def _run_sweep_finished(self) -> None:
        with self._cond:
            done, self._finished_sweeps = self._finished_sweeps, []
        for sweep in done:
            try:
                sweep.on_finished(sweep.status)
            except Exception:  # noqa: BLE001
                log.exception("sweep completion callback failed")

    def _finish_sweep_job(self, job: Job, future: Future, exc: BaseException | None) -> None:
        """Completion of a sweep item's job: deliver, requeue (pre-empted, crashed) or give up."""
        sweep, item = job.sweep, job.item
        requeue = False
        result = None
        if exc is None:
            result = future.result()
            status = result.get("status") if isinstance(result, dict) else None
            requeue = job.preempted and status == "cancelled"
        elif isinstance(exc, BrokenProcessPool):
            requeue = item.attempts < sweep.max_attempts
        with self._cond:
            sweep.running.pop(job.job_id, None)
            alive = self._sweep is sweep
            if requeue and alive:
                sweep.items.appendleft(item)
        if requeue and alive:
            self._emit(
                JobEvent(
                    "sweep",
                    JobState.REQUEUED,
                    job.job_id,
                    job.spec.label,
                    "pre-empted" if exc is None else "worker died",
                )
            )
        elif not requeue:
            self._run_callbacks(job, future, exc)
            with self._cond:
                (sweep.status.delivered if exc is None else sweep.status.lost).append(item.key)
        with self._cond:
            self._check_sweep_finished_locked(sweep)
            self._cond.notify_all()
        self._flush_events()
        self._run_sweep_finished()
