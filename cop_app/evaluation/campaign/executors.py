"""Where the tasks run: in this process, a local ``spawn`` pool, or a Dask cluster."""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

import numpy as np

from cop_app.config import Preset
from cop_app.evaluation.campaign.progress import DirectChannel, Drain, Tracker
from cop_app.evaluation.campaign.results import TaskMessage
from cop_app.evaluation.campaign.targets import CampaignError
from cop_app.evaluation.campaign.task import compute_target, init_worker

log = logging.getLogger(__name__)


DASK_CONNECT_TIMEOUT_S = 30.0
"""How long to wait for a Dask scheduler before :class:`CampaignError`."""


def _dask_executor(scheduler: str):
    try:
        import distributed
    except ImportError:
        raise CampaignError(
            f"scheduler {scheduler!r}: Dask is not installed; install it with pip install 'cop-app[dask]'"
        ) from None
    try:
        client = distributed.Client(scheduler, timeout=DASK_CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"scheduler {scheduler!r}: cannot connect to the Dask scheduler ({exc})") from None
    name = f"cop-campaign-{os.getpid()}-{time.time_ns()}"
    return client, client.get_executor(pure=False), distributed.Queue(name, client=client), _DaskChannel(name)


class _DaskChannel:
    """The tasks' end of a named ``distributed.Queue``: pickled as its name, opened inside the worker
    (a queue object itself does not survive the scheduler's deserialisation of the task)."""

    def __init__(self, name: str):
        self.name = name
        self._queue: Any = None

    def __getstate__(self) -> dict:
        return {"name": self.name}

    def __setstate__(self, state: dict) -> None:
        self.name, self._queue = state["name"], None

    def put(self, message: TaskMessage) -> None:
        if self._queue is None:
            import distributed

            self._queue = distributed.Queue(self.name)
        self._queue.put(message)


@dataclass
class _Backend:
    """Where the tasks of one campaign run: an executor (None: this process), the channel the tasks send
    progress on, and what must be closed afterwards."""

    executor: Executor | None
    channel: Any
    drain: Drain | None = None
    client: Any = None

    def close(self) -> None:
        if isinstance(self.executor, ProcessPoolExecutor):
            self.executor.shutdown(wait=True, cancel_futures=True)
        elif self.executor is not None:
            self.executor.shutdown(wait=False)  # Dask: cancels what is still pending
        if self.drain is not None:
            self.drain.close()
        if self.client is not None:
            self.client.close()


def _open_backend(preset: Preset, workers: int, scheduler: str | None, tracker: Tracker) -> _Backend:
    """A Dask executor (``scheduler``), this process (``workers == 0``) or a local ``spawn`` pool."""
    if scheduler is not None:
        client, executor, coordinator_queue, channel = _dask_executor(scheduler)
        return _Backend(executor, channel, Drain(coordinator_queue, tracker, batch=True), client)
    if workers == 0:
        return _Backend(None, DirectChannel(tracker))
    from cop_app.core.flight import get_flight

    get_flight(preset)  # build the compiled libraries once here, not in every worker at once
    ctx = multiprocessing.get_context("spawn")
    local_queue = ctx.Queue()
    executor = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=init_worker, initargs=(local_queue,)
    )
    return _Backend(executor, None, Drain(local_queue, tracker))


def compute_targets(
    preset: Preset,
    problems: Sequence[Preset],
    all_targets: np.ndarray,
    todo: Sequence[tuple[int, dict[str, dict]]],
    *,
    workers: int,
    scheduler: str | None,
    tracker: Tracker,
    on_done: Callable[[int, dict], None],
    on_failed: Callable[[int, BaseException], None],
) -> None:
    """Run the unfinished targets ``todo`` (index, stages already stored) on the chosen backend; call
    ``on_done(i, payload)`` or ``on_failed(i, exception)`` for each as it finishes."""
    pds = [p.to_dict() for p in problems]  # per target: its own planning.seed (and target)
    backend = _open_backend(preset, workers, scheduler, tracker)

    def args(i: int, known: dict[str, dict]) -> tuple:
        return pds[i], all_targets[i].tolist(), i, known, backend.channel

    try:
        if backend.executor is None:
            for i, known in todo:
                tracker.update("stage", i, running="started")
                try:
                    payload = compute_target(*args(i, known))
                except Exception as exc:
                    on_failed(i, exc)
                    continue
                on_done(i, payload)
            return
        futures: dict[Future, int] = {}
        for i, known in todo:
            futures[backend.executor.submit(compute_target, *args(i, known))] = i
            tracker.update("stage", i, running="queued")
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                payload = fut.result()
            except Exception as exc:
                on_failed(i, exc)
                continue
            on_done(i, payload)
    finally:
        backend.close()
