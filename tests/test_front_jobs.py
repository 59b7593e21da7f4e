"""The background sweep of the job manager (cop_app.app.jobs.JobManager.start_sweep), with plain worker
functions: every item once and in order, pre-emption by a user request, Cancel, a killed worker."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
from browser_helpers import wait_for as poll_until

from cop_app.app.jobs import JobManager, JobSpec, SweepItem
from cop_app.planning import front


def work(key, seconds: float, *, cancel, emit) -> dict:
    """A sweep point's stand-in: busy for ``seconds`` unless cancelled; reports where and when it ran."""
    t0 = time.monotonic()
    emit(("started", key, os.getpid()))
    while time.monotonic() - t0 < seconds:
        if cancel():
            return {"status": "cancelled", "key": key}
        time.sleep(0.005)
    return {"status": "done", "key": key, "pid": os.getpid(), "t0": t0, "t1": time.monotonic()}


def wait_for(predicate, timeout: float = 60.0, what: str = "condition") -> None:
    poll_until(predicate, timeout, what, poll_s=0.01)  # the shared poll, with this module's defaults


@pytest.fixture
def jobs():
    m = JobManager(2)
    yield m
    m.shutdown()


class Recorder:
    def __init__(self):
        self.lock = threading.Lock()
        self.results: list[dict] = []
        self.running: dict = {}  # key -> pid of the item's job, from its "started" message

    def items(self, keys, seconds):
        def item(k):
            def build():
                return JobSpec(
                    work,
                    (k, seconds),
                    label=f"item {k}",
                    on_message=lambda msg: self.running.__setitem__(msg[1], msg[2]),
                    on_done=self.done,
                )

            return SweepItem(k, build)

        return [item(k) for k in keys]

    def done(self, result):
        with self.lock:
            if result["status"] == "done":
                self.results.append(result)


def test_sweep_visits_every_grid_point_once_nearest_first(jobs):
    grid = front.simplex_grid(0.25)
    order = front.nearest_first(grid, (0.2, 0.2, 0.6))
    rec = Recorder()
    finished = threading.Event()
    status = jobs.start_sweep(rec.items(order, 0.01), parallel=1, on_finished=lambda st: finished.set())
    assert finished.wait(120), "the sweep did not finish"
    assert status.state == "done" and status.lost == []
    assert status.delivered == order  # every grid point, once, in nearest-first order
    assert [r["key"] for r in rec.results] == order
    assert jobs.starts["sweep"] == len(grid) == 15
    assert not jobs.is_busy("sweep")


def test_a_user_request_preempts_the_sweep_which_finishes_afterwards(jobs):
    rec = Recorder()
    keys = list(range(6))
    status = jobs.start_sweep(rec.items(keys, 0.6), parallel=2)
    wait_for(lambda: len(rec.running) >= 1, what="a sweep item to start")
    user: dict = {}
    t_request = time.monotonic()
    jobs.submit("point", lambda: JobSpec(work, ("user", 0.5), on_done=user.update))
    assert jobs.wait_idle(120), "the jobs did not finish"
    assert user["status"] == "done"
    # pre-empted: the user's job started at once (the running sweep items were stopped for it) ...
    assert user["t0"] - t_request < 0.45, f"the user job waited {user['t0'] - t_request:.2f} s"
    assert status.preemptions >= 1
    # ... no sweep item ran while it did, and every item still finished exactly once afterwards
    for r in rec.results:
        assert r["t1"] <= user["t0"] + 0.05 or r["t0"] >= user["t1"] - 0.05, r
    assert sorted(r["key"] for r in rec.results) == keys
    assert sorted(status.delivered) == keys and status.state == "done"


def test_cancel_stops_the_sweep(jobs):
    rec = Recorder()
    finished = threading.Event()
    status = jobs.start_sweep(rec.items(range(20), 0.3), parallel=2, on_finished=lambda st: finished.set())
    wait_for(lambda: len(rec.running) >= 2, what="two sweep items to start")
    assert "sweep" in jobs.cancel(("sweep",))
    assert finished.wait(30)
    assert status.state == "cancelled"
    assert jobs.wait_idle(30)
    assert len(rec.results) < 20
    assert jobs.starts["sweep"] <= 4


def test_a_killed_worker_mid_sweep_loses_only_its_point(jobs):
    rec = Recorder()
    keys = list(range(6))
    status = jobs.start_sweep(rec.items(keys, 0.8), parallel=2, max_attempts=2)
    wait_for(lambda: 2 in rec.running or 3 in rec.running, timeout=60, what="the third item to run")
    victim_key = 2 if 2 in rec.running else 3
    victim = rec.running[victim_key]
    done_before = {r["key"] for r in rec.results}
    os.kill(victim, signal.SIGKILL)
    assert jobs.wait_idle(120), "the sweep did not resume after the crash"
    assert jobs.pool_replacements == 1
    # the points finished before the crash were kept, every other point finished on the new pool,
    # and only the items in the broken pool were started again
    got = [r["key"] for r in rec.results]
    assert sorted(got) == keys and len(got) == len(set(got))
    assert done_before <= set(got)
    assert status.lost == [] and status.state == "done"
    assert jobs.starts["sweep"] <= len(keys) + 2
    assert victim not in {r["pid"] for r in rec.results if r["key"] not in done_before}


def test_reorder_and_status_snapshot(jobs):
    rec = Recorder()
    gate = threading.Event()
    blocker = jobs.start_sweep([], parallel=1)  # an empty sweep is done at once
    assert blocker.state == "done"
    jobs.submit("plan", lambda: (gate.wait(10), JobSpec(work, ("plan", 0.3)))[1])  # foreground: sweep waits
    status = jobs.start_sweep(rec.items([0, 1, 2, 3], 0.01), parallel=1)
    jobs.reorder_sweep([3, 2])
    gate.set()
    assert jobs.wait_idle(60)
    assert status.delivered == [3, 2, 0, 1]
    snap = jobs.sweep_status()
    assert snap.finished and snap.delivered == [3, 2, 0, 1] and snap is not status
    assert np.isfinite(len(snap.delivered))
