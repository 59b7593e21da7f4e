"""The worker processes: a ``spawn``-context process pool whose workers die with the server.

Forked workers would inherit the server's listening socket, hence ``spawn``. Each worker, when it
starts (:func:`init_worker`), arranges to die with the server even after ``SIGKILL``
(:func:`cop_app.lifetime.die_with_parent`), uses one BLAS thread (two cores are shared with the
server) and runs at a lower CPU priority (:data:`WORKER_NICE`). A job's function runs through
:func:`run_in_worker`, which wires its ``cancel()`` to a Manager Event and its ``emit(message)``
to the Manager queue the server's relay thread reads (each message tagged :class:`Relayed`).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any, NamedTuple

from cop_app.lifetime import die_with_parent

WORKER_NICE = 5
"""Workers run at a lower CPU priority than the server, which keeps the UI responsive."""


def init_worker(parent_pid: int | None = None) -> None:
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


def run_in_worker(fn, job_id: int, queue, cancel_event, args: tuple, kwargs: dict):
    """Entry point in the worker: wire ``cancel`` and ``emit`` to the Manager event and queue."""

    def emit(message) -> None:
        queue.put(Relayed(job_id, message))

    def cancel() -> bool:
        return cancel_event.is_set()

    return fn(*args, cancel=cancel, emit=emit, **kwargs)


def new_executor(workers: int, ctx) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes of the multiprocessing context ``ctx`` (``spawn``)."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=init_worker, initargs=(os.getpid(),))
