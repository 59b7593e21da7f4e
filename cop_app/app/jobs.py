"""Background jobs of the dashboard: a spawn-context process pool with one coalescing slot per kind.

A *kind* (``"plan"``, ``"point"``, ``"evaluation"``, ...) runs at most one job at a time, and keeps
at most one request waiting (a queue of depth 1): a newer request replaces the waiting one, the
running job is never restarted. A request may be *debounced*: it waits until no newer request of
its kind came for ``debounce_s`` (a slider drag fires dozens of updates; only the last one runs).
A request is a ``build()`` callable returning the :class:`JobSpec` *when the job starts*, so it
sees the state of that moment (e.g. what is still left to evaluate).

* **Workers** are a ``ProcessPoolExecutor`` of the ``spawn`` context (forked workers would inherit
  the server's listening socket). Worker functions are top-level (:mod:`cop_app.app.workers`).
* **Cancel** is cooperative: each job gets a ``multiprocessing.Manager`` Event; the worker sees it
  as a ``cancel()`` callable that the optimiser polls at every objective evaluation.
* **Progress** and partial results travel through a Manager queue; a relay thread hands them to
  the job's ``on_message`` in the server (never after the job's ``on_done``).
* **Parent death**: workers and the Manager process die with the server, even after ``SIGKILL``
  (:func:`cop_app.lifetime.die_with_parent`).
* **Crash recovery**: a worker that dies (e.g. SIGKILL) breaks the pool; every job in it reports
  an error through ``on_error``, the pool is replaced and waiting requests run on the new one.

* **Background sweep** (:meth:`JobManager.start_sweep`): a queue of :class:`SweepItem` (e.g. the
  weight grid of the Pareto front) run up to ``parallel`` at a time whenever no *foreground* job
  (``preempted_by``: by default ``plan`` and ``point``) runs or waits. A foreground request
  pre-empts it: the running sweep items are cancelled and go back to the head of the queue, and
  the sweep resumes once the foreground is idle. Cancel stops it. A worker that dies takes only
  the items that were in the broken pool: each goes back to the queue (at most ``max_attempts``
  starts per item, then it is reported lost), and the sweep continues on the new pool.

One dispatcher thread starts jobs and runs their completion callbacks, in order.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing.managers import SyncManager
from typing import Any, NamedTuple

from cop_app.lifetime import die_with_parent
from cop_app.vocabulary import JobState

log = logging.getLogger(__name__)

WORKER_NICE = 5
"""Workers run at a lower CPU priority than the server, which keeps the UI responsive."""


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
class _Job:
    job_id: int
    kind: str
    spec: JobSpec
    cancel_event: Any
    future: Future | None = None
    executor: ProcessPoolExecutor | None = None
    finished: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)
    started_at: float = field(default_factory=time.monotonic)
    sweep: Any = None
    """The :class:`_Sweep` a sweep item's job belongs to."""
    item: SweepItem | None = None
    preempted: bool = False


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
class _Sweep:
    items: collections.deque
    parallel: int
    preempted_by: tuple[str, ...]
    max_attempts: int
    status: SweepStatus
    on_finished: Callable[[SweepStatus], None] | None
    running: dict = field(default_factory=dict)
    """job id -> (SweepItem, _Job)."""
    starting: int = 0
    finished_called: bool = False


@dataclass
class _Request:
    build: Callable[[], JobSpec | None]
    due: float
    label: str


def _init_worker(parent_pid: int | None = None) -> None:
    """Worker start: dies with the server, one BLAS thread (2 shared cores), lower priority."""
    die_with_parent(parent_pid)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        os.nice(WORKER_NICE)
    except OSError:  # pragma: no cover - not permitted on some systems
        pass


class Relayed(NamedTuple):
    """What a worker puts on the Manager queue: the job's id and one message it emitted."""

    job_id: int
    message: Any


def _run_in_worker(fn, job_id: int, queue, cancel_event, args: tuple, kwargs: dict):
    """Entry point in the worker: wire ``cancel`` and ``emit`` to the Manager event and queue."""

    def emit(message) -> None:
        queue.put(Relayed(job_id, message))

    def cancel() -> bool:
        return cancel_event.is_set()

    return fn(*args, cancel=cancel, emit=emit, **kwargs)


class JobManager:
    """Process pool, one coalescing request slot per job kind, cancel, progress relay, crash recovery.

    Args:
        workers: processes in the pool.
        on_event: called (from the manager's threads) with every :class:`JobEvent`.

    Attributes:
        starts: ``collections.Counter`` of jobs started per kind (what the coalescing saves shows here).
    """

    def __init__(self, workers: int = 2, *, on_event: Callable[[JobEvent], None] | None = None):
        if workers < 1:
            raise ValueError(f"workers: expected at least 1, got {workers}")
        self.workers = int(workers)
        self.on_event = on_event
        self.starts: collections.Counter[str] = collections.Counter()
        self.pool_replacements = 0
        self._ctx = multiprocessing.get_context("spawn")
        self._manager = SyncManager(ctx=self._ctx)
        self._manager.start(die_with_parent, (os.getpid(),))  # the Manager process dies with the server too
        self._queue = self._manager.Queue()
        self._executor = self._new_executor()
        self._cond = threading.Condition()
        self._ids = itertools.count(1)
        self._running: dict[str, _Job] = {}
        self._direct: dict[int, _Job] = {}
        self._pending: dict[str, _Request] = {}
        self._starting: set[str] = set()
        """Kinds taken from the waiting slot and being built/submitted (busy, not yet running)."""
        self._completions: collections.deque[_Job] = collections.deque()
        self._jobs: dict[int, _Job] = {}
        self._event_buffer: list[JobEvent] = []
        self._finished_sweeps: list[_Sweep] = []
        self._sweep: _Sweep | None = None
        self.last_sweep: SweepStatus | None = None
        """Status of the latest background sweep (running or finished)."""
        self._closed = False
        self._dispatcher = threading.Thread(target=self._dispatch_loop, name="cop-jobs-dispatch", daemon=True)
        self._relay = threading.Thread(target=self._relay_loop, name="cop-jobs-relay", daemon=True)
        self._dispatcher.start()
        self._relay.start()

    # ------------------------------------------------------------------ public
    def submit(
        self, kind: str, build: Callable[[], JobSpec | None], *, debounce_s: float = 0.0, label: str = ""
    ) -> None:
        """Request a job of ``kind``; replaces a waiting request of that kind (latest wins).

        ``build()`` is called when the job starts and returns its :class:`JobSpec` (``None``: nothing
        left to do). The job starts once no job of ``kind`` runs and ``debounce_s`` passed without
        a newer request.
        """
        with self._cond:
            if self._closed:
                raise RuntimeError("the job manager is shut down")
            old = self._pending.get(kind)
            self._pending[kind] = _Request(build, time.monotonic() + max(0.0, debounce_s), label)
            self._preempt_sweep_locked(kind)
            self._cond.notify_all()
        self._flush_events()
        if old is not None:
            self._emit(JobEvent(kind, JobState.SUPERSEDED, label=old.label))
        self._emit(JobEvent(kind, JobState.QUEUED, label=label))

    def run(self, spec: JobSpec, kind: str = "direct") -> None:
        """Start a job now, outside the coalescing slots (e.g. a file export)."""
        with self._cond:
            if self._closed:
                raise RuntimeError("the job manager is shut down")
            job = self._start_locked(kind, spec)
            if job is not None:
                self._direct[job.job_id] = job
        self._flush_events()

    def cancel(self, kinds: tuple[str, ...] | None = None) -> list[str]:
        """Cancel running jobs and drop waiting requests (of ``kinds``, default all); returns the kinds hit."""
        hit = []
        with self._cond:
            if self._sweep is not None and (kinds is None or "sweep" in kinds):
                self._stop_sweep_locked("cancelled")
                hit.append("sweep")
            for kind in list(self._pending):
                if kinds is None or kind in kinds:
                    req = self._pending.pop(kind)
                    hit.append(kind)
                    self._emit_later(JobEvent(kind, JobState.CANCELLED, label=req.label, message="request dropped"))
            for kind, job in self._running.items():
                if kinds is None or kind in kinds:
                    hit.append(kind)
                    try:
                        job.cancel_event.set()
                    except (OSError, EOFError, BrokenPipeError) as exc:  # pragma: no cover - manager gone
                        log.warning("could not signal cancel to job %s: %s", job.job_id, exc)
        self._flush_events()
        self._run_sweep_finished()
        return sorted(set(hit))

    def is_busy(self, kind: str | None = None) -> bool:
        """Whether a job (of ``kind``) runs or waits."""
        with self._cond:
            if kind is None:
                return bool(
                    self._running
                    or self._pending
                    or self._starting
                    or self._direct
                    or self._completions
                    or self._sweep is not None
                )
            if kind == "sweep":
                return self._sweep is not None
            return kind in self._running or kind in self._pending or kind in self._starting

    def wait_idle(self, timeout: float = 60.0, kind: str | None = None) -> bool:
        """Block until nothing (of ``kind``) runs or waits; False on timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.is_busy(kind):
                return True
            time.sleep(0.02)
        return not self.is_busy(kind)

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
            self._sweep = _Sweep(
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

    def worker_pids(self) -> list[int]:
        """Process ids of the pool's live workers."""
        processes = getattr(self._executor, "_processes", None) or {}
        return [p.pid for p in list(processes.values()) if p.is_alive()]

    def shutdown(self, timeout: float = 5.0) -> None:
        """Cancel everything, stop the threads, the pool and the Manager (idempotent)."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._pending.clear()
            for job in [*self._running.values(), *self._direct.values()]:
                try:
                    job.cancel_event.set()
                except Exception:  # noqa: BLE001 - best effort while shutting down
                    pass
            self._cond.notify_all()
        executor = self._executor
        processes = list((getattr(executor, "_processes", None) or {}).values())
        executor.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + timeout
        for p in processes:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():  # a job that ignores cancel: our own worker, end it
                p.terminate()
                p.join(1.0)
        self._dispatcher.join(timeout)
        try:
            self._manager.shutdown()
        except Exception:  # noqa: BLE001
            pass
        self._relay.join(timeout)

    # ------------------------------------------------------------------ internals: sweep
    def _foreground_busy_locked(self, kinds: tuple[str, ...]) -> bool:
        return any(k in self._running or k in self._pending or k in self._starting for k in kinds)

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

    def _check_sweep_finished_locked(self, sweep: _Sweep) -> None:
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

    def _finish_sweep_job(self, job: _Job, future: Future, exc: BaseException | None) -> None:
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

    # ------------------------------------------------------------------ internals
    def _new_executor(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.workers, mp_context=self._ctx, initializer=_init_worker, initargs=(os.getpid(),)
        )

    def _emit_later(self, event: JobEvent) -> None:
        """Queue an event while holding the condition; :meth:`_flush_events` sends it after."""
        self._event_buffer.append(event)

    def _flush_events(self) -> None:
        with self._cond:
            events, self._event_buffer = self._event_buffer, []
        for e in events:
            self._emit(e)

    def _emit(self, event: JobEvent) -> None:
        if self.on_event is None:
            return
        try:
            self.on_event(event)
        except Exception:  # noqa: BLE001 - a display callback must not kill the manager
            log.exception("job event callback failed")

    def _start_locked(self, kind: str, spec: JobSpec) -> _Job | None:
        """Submit a job to the pool (caller holds the condition). Replaces a broken pool once."""
        job_id = next(self._ids)
        job = _Job(job_id, kind, spec, self._manager.Event())
        for attempt in range(2):
            try:
                job.executor = self._executor
                job.future = self._executor.submit(
                    _run_in_worker, spec.fn, job_id, self._queue, job.cancel_event, spec.args, spec.kwargs
                )
                break
            except (BrokenProcessPool, RuntimeError) as exc:
                if attempt:
                    self._emit_later(JobEvent(kind, JobState.FAILED, job_id, spec.label, f"could not start: {exc}"))
                    return None
                self._replace_pool_locked(self._executor, f"the worker pool was unusable ({exc})")
        self._jobs[job_id] = job
        self.starts[kind] += 1
        job.future.add_done_callback(lambda _f, job=job: self._completed(job))
        self._emit_later(JobEvent(kind, JobState.STARTED, job_id, spec.label))
        return job

    def _replace_pool_locked(self, broken: ProcessPoolExecutor, why: str) -> None:
        if broken is not self._executor:
            return  # already replaced
        log.warning("replacing the worker pool: %s", why)
        broken.shutdown(wait=False, cancel_futures=True)
        self._executor = self._new_executor()
        self.pool_replacements += 1
        self._emit_later(JobEvent("pool", JobState.POOL_REPLACED, message=why))

    def _completed(self, job: _Job) -> None:
        with self._cond:
            self._completions.append(job)
            self._cond.notify_all()

    def _dispatch_loop(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._closed:
                        return
                    now = time.monotonic()
                    due = [k for k, r in self._pending.items() if k not in self._running and r.due <= now]
                    if self._completions or due or self._sweep_can_start_locked():
                        break
                    waits = [r.due - now for k, r in self._pending.items() if k not in self._running]
                    self._cond.wait(timeout=min(waits) if waits else None)
                completions = list(self._completions)
                self._completions.clear()
            for job in completions:
                self._finish(job)
            with self._cond:
                now = time.monotonic()
                starting = []
                for kind in list(self._pending):
                    req = self._pending[kind]
                    if kind not in self._running and req.due <= now:
                        del self._pending[kind]
                        self._starting.add(kind)  # stays busy between the waiting and running slots
                        starting.append((kind, req))
            for kind, req in starting:
                try:
                    try:
                        spec = req.build()
                    except Exception as exc:  # noqa: BLE001 - a bad request is reported, not fatal
                        log.exception("building a %s job failed", kind)
                        self._emit(
                            JobEvent(kind, JobState.FAILED, label=req.label, message=f"{type(exc).__name__}: {exc}")
                        )
                        continue
                    if spec is None:
                        self._emit(JobEvent(kind, JobState.DONE, label=req.label, message="nothing to do"))
                        continue
                    with self._cond:
                        if self._closed:
                            return
                        job = self._start_locked(kind, spec)
                        if job is not None:
                            self._running[kind] = job
                finally:
                    with self._cond:
                        self._starting.discard(kind)
                        self._cond.notify_all()
                self._flush_events()
            self._start_sweep_items()

    def _finish(self, job: _Job) -> None:
        """Completion of one job: the pool's replacement after a crash, its callbacks, then its slot.

        The job keeps its kind's slot until its callbacks have run, so :meth:`is_busy` stays true
        until the results are in the state (and a waiting request starts only after that).
        """
        future = job.future
        exc = future.exception() if not future.cancelled() else RuntimeError("not started (pool shut down)")
        if isinstance(exc, BrokenProcessPool):
            with self._cond:
                self._replace_pool_locked(job.executor, "a worker process died")
            self._flush_events()
        if job.sweep is not None:
            try:
                self._finish_sweep_job(job, future, exc)
            finally:
                with self._cond:
                    self._jobs.pop(job.job_id, None)
                    self._cond.notify_all()
            return
        try:
            self._run_callbacks(job, future, exc)
        finally:
            with self._cond:
                if self._running.get(job.kind) is job:
                    del self._running[job.kind]
                self._direct.pop(job.job_id, None)
                self._jobs.pop(job.job_id, None)
                self._cond.notify_all()

    def _run_callbacks(self, job: _Job, future: Future, exc: BaseException | None) -> None:
        spec = job.spec
        with job.lock:
            job.finished = True
            try:
                if exc is None:
                    result = future.result()
                    status = result.get("status", "done") if isinstance(result, dict) else "done"
                    if spec.on_done is not None:
                        spec.on_done(result)
                    what = JobState.CANCELLED if status == "cancelled" else JobState.DONE
                    self._emit(JobEvent(job.kind, what, job.job_id, spec.label, str(status)))
                else:
                    if isinstance(exc, BrokenProcessPool):
                        log.warning("%s job %s: %s", job.kind, job.job_id, exc)
                        text = f"{job.kind} job: the worker process died; the pool was restarted, try again"
                    else:
                        text = f"{job.kind} job failed: {type(exc).__name__}: {exc}"
                    log.error("%s", text)
                    if spec.on_error is not None:
                        spec.on_error(text)
                    self._emit(JobEvent(job.kind, JobState.FAILED, job.job_id, spec.label, text))
            except Exception:  # noqa: BLE001
                log.exception("completion callback of %s job %s failed", job.kind, job.job_id)

    def _relay_loop(self) -> None:
        import queue as queue_module

        while True:
            try:
                relayed: Relayed = self._queue.get(timeout=0.2)
            except queue_module.Empty:
                if self._closed:
                    return
                continue
            except (EOFError, OSError, BrokenPipeError):  # the Manager is gone: shut down
                return
            with self._cond:
                job = self._jobs.get(relayed.job_id)
            if job is None or job.spec.on_message is None:
                continue
            with job.lock:
                if job.finished:
                    continue
                try:
                    job.spec.on_message(relayed.message)
                except Exception:  # noqa: BLE001
                    log.exception("message callback of %s job %s failed", job.kind, relayed.job_id)
