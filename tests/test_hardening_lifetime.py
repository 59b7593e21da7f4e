"""No process outlives a SIGKILLed parent: ``plan --workers``, ``serve`` (workers, Manager, resource
tracker) and the campaign's worker pool, through :func:`cop_app.lifetime.die_with_parent`.

The oracle is the process table (psutil): every descendant recorded before the kill must be gone
within a few seconds after it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import psutil
import pytest

REAP_TIMEOUT_S = 8.0


def _descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _wait_for_descendants(proc: subprocess.Popen, n: int, timeout: float = 60.0) -> list[psutil.Process]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the parent exited early: {proc.stderr.read() if proc.stderr else ''}"
        found = _descendants(proc.pid)
        if len(found) >= n:
            time.sleep(0.5)  # let the rest start too
            return _descendants(proc.pid)
        time.sleep(0.1)
    raise AssertionError(f"fewer than {n} child processes after {timeout} s: {_descendants(proc.pid)}")


def _alive(processes: list[psutil.Process]) -> list[psutil.Process]:
    out = []
    for p in processes:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def _kill_and_check_orphans(proc: subprocess.Popen, children: list[psutil.Process]) -> float:
    """SIGKILL the parent; returns how long its last descendant took to go (s)."""
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = t0 + REAP_TIMEOUT_S
    while time.monotonic() < deadline and _alive(children):
        time.sleep(0.05)
    left = _alive(children)
    for p in left:  # never leave them behind, even when the test fails
        p.kill()
    assert not left, f"still alive {REAP_TIMEOUT_S} s after SIGKILL of the parent: {[p.cmdline()[:3] for p in left]}"
    return time.monotonic() - t0


POOL_PARENT = textwrap.dedent(
    """
    import sys, time
    from cop_app import cli
    ex = cli.common.process_pool(2)
    futures = [ex.submit(time.sleep, 600) for _ in range(2)]
    print("ready", flush=True)
    time.sleep(600)
    """
)


def test_plan_style_pool_dies_with_a_sigkilled_parent():
    proc = subprocess.Popen([sys.executable, "-c", POOL_PARENT], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        children = _wait_for_descendants(proc, 2)
        assert len(children) >= 2
        took = _kill_and_check_orphans(proc, children)
        assert took < REAP_TIMEOUT_S
    finally:
        if proc.poll() is None:
            proc.kill()


PROGRAM_PARENT = textwrap.dedent(
    """
    import sys
    from cop_app.lifetime import run_with_parent
    # a program that starts its own children, as the C compiler driver starts cc1, as and ld
    run_with_parent(["sh", "-c", "sleep 600 & sleep 600 & wait"], timeout_s=900)
    """
)


def test_an_external_program_and_its_children_die_with_a_sigkilled_parent():
    """The compiler of a first build (``core.codegen``) must not outlive a killed ``plan``: the guard,
    the program and the program's own children all end."""
    proc = subprocess.Popen([sys.executable, "-c", PROGRAM_PARENT], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        children = _wait_for_descendants(proc, 4)  # guard, sh, two sleeps
        assert sum(c.cmdline() == ["sleep", "600"] for c in children) == 2
        took = _kill_and_check_orphans(proc, children)
        assert took < REAP_TIMEOUT_S
    finally:
        if proc.poll() is None:
            proc.kill()


def test_an_external_program_that_runs_too_long_is_ended_with_its_children():
    from cop_app.lifetime import run_with_parent

    before = {p.pid for p in psutil.Process().children(recursive=True)}
    t0 = time.monotonic()
    with pytest.raises(subprocess.TimeoutExpired):
        run_with_parent(["sh", "-c", "sleep 600 & sleep 600 & wait"], timeout_s=1.0)
    assert time.monotonic() - t0 < 5.0
    time.sleep(0.2)
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before]
    assert not _alive(left), [p.cmdline() for p in _alive(left)]
    assert not [p for p in psutil.process_iter(["cmdline"]) if p.info["cmdline"] == ["sleep", "600"]]


def test_an_external_program_that_fails_raises_with_its_output():
    from cop_app.lifetime import run_with_parent

    with pytest.raises(subprocess.CalledProcessError) as err:
        run_with_parent(["sh", "-c", "echo done; echo 'no such file' >&2; exit 3"], timeout_s=30)
    assert err.value.returncode == 3
    assert err.value.stdout == b"done\n" and err.value.stderr == b"no such file\n"
    assert run_with_parent(["sh", "-c", "echo ok"], timeout_s=30).stdout == b"ok\n"


CAMPAIGN_PARENT = textwrap.dedent(
    """
    import multiprocessing, time
    from concurrent.futures import ProcessPoolExecutor
    from cop_app.evaluation import campaign
    ctx = multiprocessing.get_context("spawn")
    ex = ProcessPoolExecutor(2, mp_context=ctx, initializer=campaign.init_worker, initargs=(ctx.Queue(),))
    # both workers past their initializer (it runs before a worker's first task; the import of the
    # numerics before it can take many seconds on a loaded machine)
    list(ex.map(time.sleep, [1.0] * 4))
    futures = [ex.submit(time.sleep, 600) for _ in range(2)]
    print("ready", flush=True)
    time.sleep(600)
    """
)


def test_campaign_workers_die_with_a_sigkilled_parent():
    proc = subprocess.Popen(
        [sys.executable, "-c", CAMPAIGN_PARENT], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        children = _wait_for_descendants(proc, 3)  # 2 workers and the queue's resource tracker
        _kill_and_check_orphans(proc, children)
    finally:
        if proc.poll() is None:
            proc.kill()


THREAD_PARENT = textwrap.dedent(
    """
    import multiprocessing, os, sys, threading, time
    from cop_app.lifetime import die_with_parent

    def child(parent):
        die_with_parent(parent)
        time.sleep(600)

    if __name__ == "__main__":
        ctx = multiprocessing.get_context("spawn")
        box = []
        def start():  # started from a thread that ends right away: PDEATHSIG fires, the child must stay
            p = ctx.Process(target=child, args=(os.getpid(),))
            p.start()
            box.append(p)
        t = threading.Thread(target=start)
        t.start()
        t.join()
        time.sleep(3.0)
        print("alive" if box[0].is_alive() else "dead", flush=True)
        time.sleep(600)
    """
)


def test_a_child_started_from_an_ended_thread_lives_until_the_parent_process_dies(tmp_path):
    script = tmp_path / "thread_parent.py"
    script.write_text(THREAD_PARENT)
    proc = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path
    )
    try:
        line = proc.stdout.readline().strip()
        assert line == "alive", f"the child died with its starting thread, not with the parent ({line!r})"
        children = _descendants(proc.pid)
        assert children
        _kill_and_check_orphans(proc, children)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow
def test_serve_leaves_no_process_after_sigkill(tmp_path):
    """The issue's case: SIGKILL of ``serve`` left 4 children (workers, Manager, resource tracker)."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cop_app.cli",
            "serve",
            "--port",
            "0",
            "--workers",
            "2",
            "--store",
            str(tmp_path / "s.sqlite"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        children = _wait_for_descendants(proc, 4, timeout=90)  # Manager, resource tracker, 2 warm-up workers
        _kill_and_check_orphans(proc, children)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow
def test_plan_with_workers_leaves_no_process_after_sigkill(tmp_path):
    """The issue's case: SIGKILL of ``plan --workers 2`` left 2 workers and the resource tracker."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "cop_app.cli", "plan", "--preset", "demo", "--workers", "2", "--no-store"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        children = _wait_for_descendants(proc, 2, timeout=300)
        _kill_and_check_orphans(proc, children)
    finally:
        if proc.poll() is None:
            proc.kill()
