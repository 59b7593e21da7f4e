"""Progress plumbing: the coordinator's tracker, the channels tasks send on, a text progress line."""

from __future__ import annotations

import logging
import queue as queue_module
import sys
import threading
import time
from collections.abc import Callable
from typing import IO

from cop_app.evaluation.campaign.results import CampaignProgress, TaskMessage

log = logging.getLogger(__name__)


class Tracker:
    """Coordinator-side progress state; every change calls the user's callback (serialised)."""

    def __init__(self, total: int, callback: Callable[[CampaignProgress], None] | None):
        self.total, self.callback = total, callback
        self.loaded = self.computed = self.failed = 0
        self.running: dict[int, str] = {}
        self.t0 = time.perf_counter()
        self.lock = threading.Lock()

    def emit(self, event: str, index: int | None = None) -> None:
        if self.callback is None:
            return
        snap = CampaignProgress(
            total=self.total,
            done=self.loaded + self.computed,
            loaded=self.loaded,
            computed=self.computed,
            failed=self.failed,
            running=dict(sorted(self.running.items())),
            event=event,
            index=index,
            elapsed_s=time.perf_counter() - self.t0,
        )
        try:
            self.callback(snap)
        except Exception:  # a broken display must not stop the campaign
            log.exception("campaign progress callback failed")

    def update(self, event: str, index: int | None = None, running: str | None = None) -> None:
        with self.lock:
            if event == "loaded":
                self.loaded += 1
            elif event == "computed":
                self.computed += 1
            elif event == "failed":
                self.failed += 1
            if index is not None:
                if running is None:
                    self.running.pop(index, None)
                else:
                    self.running[index] = running
            self.emit(event, index)

    def message(self, msg: TaskMessage) -> None:
        """A task's :class:`StageMessage` or :class:`PhaseMessage`."""
        with self.lock:
            if msg.index in self.running:  # a late message of a finished task is dropped
                self.running[msg.index] = msg.text()
                self.emit("stage", msg.index)


class DirectChannel:
    """In-process channel (``workers=0``): messages go straight to the tracker."""

    def __init__(self, tracker: Tracker):
        self.tracker = tracker

    def put(self, msg: TaskMessage) -> None:
        self.tracker.message(msg)


DRAIN_RETRIES = 20
"""Consecutive failed reads of the tasks' queue after which the progress drain gives up (logged each)."""
DRAIN_RETRY_WAIT_S = 0.5
"""s between two reads of the tasks' queue after a failed one."""


class Drain:
    """A thread moving messages from the tasks' queue to the tracker.

    ``source`` is a ``multiprocessing`` queue (blocking ``get`` with a timeout) or, with ``batch``, a
    ``distributed.Queue`` polled with ``get(batch=True)`` (a timed-out ``get`` there logs an error on
    the scheduler every time).
    """

    def __init__(self, source, tracker: Tracker, batch: bool = False):
        self.source, self.tracker, self.batch = source, tracker, batch
        self.stop = threading.Event()
        self.given_up = False
        """True when the queue failed more than :data:`DRAIN_RETRIES` times in a row."""
        self.thread = threading.Thread(target=self._run, name="campaign-progress", daemon=True)
        self.thread.start()

    def _fetch(self) -> list:
        if self.batch:
            messages = list(self.source.get(batch=True))
            if not messages:
                self.stop.wait(0.2)
            return messages
        try:
            return [self.source.get(timeout=0.2)]
        except queue_module.Empty:
            return []

    def _run(self) -> None:
        failures = 0  # consecutive failed reads
        while not self.stop.is_set():
            try:
                messages = self._fetch()
            except Exception as exc:  # a queue closed at shutdown, a lost scheduler connection
                if self.stop.is_set():
                    return
                failures += 1
                if failures > DRAIN_RETRIES:
                    log.error(
                        "campaign progress: the task queue failed %d times in a row (%s: %s); progress "
                        "display stopped, the campaign goes on",
                        failures,
                        type(exc).__name__,
                        exc,
                    )
                    self.given_up = True
                    return
                log.warning(
                    "campaign progress: reading the task queue failed (%s: %s); retry %d of %d in %.1f s",
                    type(exc).__name__,
                    exc,
                    failures,
                    DRAIN_RETRIES,
                    DRAIN_RETRY_WAIT_S,
                )
                if self.stop.wait(DRAIN_RETRY_WAIT_S):
                    return
                continue
            failures = 0
            for msg in messages:
                try:
                    self.tracker.message(msg)
                except Exception:
                    log.exception("bad progress message %r", msg)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)


class ProgressLine:
    """A one-line text progress display (``\\r``-updated on a terminal, one line per target otherwise).

    ``[campaign] 3/20 targets (1 loaded, 0 failed) 00:42 | #3 sis 12 | #4 evaluation``
    """

    def __init__(self, stream: IO[str] | None = None, min_interval_s: float = 0.1):
        self.stream = stream if stream is not None else sys.stderr
        self.min_interval_s = min_interval_s
        self.interactive = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0
        self._width = 0
        self._previous = ""

    @staticmethod
    def format(p: CampaignProgress) -> str:
        m, s = divmod(int(p.elapsed_s), 60)
        head = f"[campaign] {p.done}/{p.total} targets ({p.loaded} loaded, {p.failed} failed) {m:02d}:{s:02d}"
        active = [f"#{i} {what}" for i, what in p.running.items() if what != "queued"]
        queued = sum(what == "queued" for what in p.running.values())
        return " | ".join([head, *active, *([f"{queued} queued"] if queued else [])])

    def __call__(self, p: CampaignProgress) -> None:
        line = self.format(p)
        if not self.interactive:  # a log file: one line per finished target, no repeats
            if p.event in ("start", "loaded", "computed", "failed", "finished") and line != self._previous:
                self._previous = line
                self.stream.write(line + "\n")
                self.stream.flush()
            return
        now = time.monotonic()
        if p.event == "stage" and now - self._last < self.min_interval_s:
            return
        self._last = now
        pad = max(self._width - len(line), 0)
        self._width = len(line)
        self.stream.write("\r" + line + " " * pad + ("\n" if p.event == "finished" else ""))
        self.stream.flush()
