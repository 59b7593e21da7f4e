"""Background jobs of the dashboard: a process pool with one coalescing slot per kind.

A *kind* (``"plan"``, ``"point"``, ``"evaluation"``, ...) runs at most one job at a time, and keeps
at most one request waiting (a queue of depth 1): a newer request replaces the waiting one, the
running job is never restarted. A request may be *debounced*: it waits until no newer request of
its kind came for ``debounce_s`` (a slider drag fires dozens of updates; only the last one runs).
A request is a ``build()`` callable returning the :class:`~cop_app.app.job.JobSpec` *when the job
starts*, so it sees the state of that moment (e.g. what is still left to evaluate).

* **Workers** are a ``ProcessPoolExecutor`` of the ``spawn`` context (:mod:`cop_app.app.pool`;
  worker functions are top-level, :mod:`cop_app.app.workers`).
* **Cancel** is cooperative: each job gets a ``multiprocessing.Manager`` Event; the worker sees it
  as a ``cancel()`` callable that the optimiser polls at every objective evaluation.
* **Progress** and partial results travel through a Manager queue; a relay thread hands them to
  the job's ``on_message`` in the server (never after the job's ``on_done``).
* **Parent death**: workers and the Manager process die with the server, even after ``SIGKILL``
  (:func:`cop_app.lifetime.die_with_parent`).
* **Crash recovery**: a worker that dies (e.g. SIGKILL) breaks the pool; every job in it reports
  an error through ``on_error``, the pool is replaced and waiting requests run on the new one.
* **Background sweep** (:meth:`JobManager.start_sweep`, :mod:`cop_app.app.background_sweep`): a
  queue of items run whenever no foreground job runs or waits, pre-empted by one.

One dispatcher thread starts jobs and runs their completion callbacks, in order.
"""

from __future__ import annotations

import collections
import itertools
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.managers import SyncManager

from cop_app.app.background_sweep import Sweep, SweepItem, SweepScheduling, SweepStatus
from cop_app.app.job import Job, JobEvent, JobSpec, Request
from cop_app.app.pool import WORKER_NICE, Relayed, new_executor, run_in_worker
from cop_app.lifetime import die_with_parent
from cop_app.vocabulary import JobState

__all__ = ["WORKER_NICE", "JobEvent", "JobManager", "JobSpec", "SweepItem", "SweepStatus"]

log = logging.getLogger(__name__)


class JobManager(SweepScheduling):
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
        self._running: dict[str, Job] = {}
        self._direct: dict[int, Job] = {}
        self._pending: dict[str, Request] = {}
        self._starting: set[str] = set()
        """Kinds taken from the waiting slot and being built/submitted (busy, not yet running)."""
        self._completions: collections.deque[Job] = collections.deque()
        self._jobs: dict[int, Job] = {}
        self._event_buffer: list[JobEvent] = []
        self._finished_sweeps: list[Sweep] = []
        self._sweep: Sweep | None = None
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
            self._pending[kind] = Request(build, time.monotonic() + max(0.0, debounce_s), label)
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

    def _foreground_busy_locked(self, kinds: tuple[str, ...]) -> bool:
        """Whether a job of one of ``kinds`` runs, waits or is being started (what pre-empts a sweep)."""
        return any(k in self._running or k in self._pending or k in self._starting for k in kinds)

    # ------------------------------------------------------------------ internals
    def _new_executor(self) -> ProcessPoolExecutor:
        return new_executor(self.workers, self._ctx)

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

    def _start_locked(self, kind: str, spec: JobSpec) -> Job | None:
        """Submit a job to the pool (caller holds the condition). Replaces a broken pool once."""
        job_id = next(self._ids)
        job = Job(job_id, kind, spec, self._manager.Event())
        for attempt in range(2):
            try:
                job.executor = self._executor
                job.future = self._executor.submit(
                    run_in_worker, spec.fn, job_id, self._queue, job.cancel_event, spec.args, spec.kwargs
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

    def _completed(self, job: Job) -> None:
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

    def _finish(self, job: Job) -> None:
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

    def _run_callbacks(self, job: Job, future: Future, exc: BaseException | None) -> None:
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
