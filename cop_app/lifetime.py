"""Child processes that die with their parent: no worker outlives a killed ``plan``, ``serve`` or ``campaign``.

Call :func:`die_with_parent` first thing in a child process (as a ``ProcessPoolExecutor`` or
``multiprocessing`` Manager ``initializer``). Two mechanisms, either one suffices:

* **Linux parent-death signal** (``prctl(PR_SET_PDEATHSIG)`` through ``ctypes``): the kernel
  signals the child the moment its parent goes, even after ``SIGKILL``. The kernel sends it when
  the parent *thread* that started the child ends (a pool may start workers from a short-lived
  thread), so the handler checks that the parent *process* is really gone (``os.getppid()``
  changed: the child was re-parented) before ending the child, and ignores the signal otherwise.
* **Watchdog** (every platform): a daemon thread polls ``os.getppid()`` every
  :data:`WATCHDOG_INTERVAL_S` and ends the child once it has been re-parented.

A child ends with ``os._exit(EXIT_CODE)``: no cleanup that could block on the dead parent's pipes.

An external program (the C compiler, which itself starts ``cc1``, ``as`` and ``ld``) cannot call
:func:`die_with_parent`; :func:`run_with_parent` runs it under a small Python guard that leads its
own process group, watches the parent the same two ways and kills the whole group when it goes.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time

__all__ = ["EXIT_CODE", "WATCHDOG_INTERVAL_S", "die_with_parent", "run_with_parent"]

log = logging.getLogger(__name__)

WATCHDOG_INTERVAL_S = 0.5
"""How often the watchdog thread checks that the parent process is alive, s."""
EXIT_CODE = 70
"""Exit status of a child that ended because its parent died."""
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_DEATH_SIGNAL = signal.SIGUSR2 if hasattr(signal, "SIGUSR2") else None


def _orphaned(parent_pid: int) -> bool:
    return os.getppid() != parent_pid


def _exit() -> None:
    os._exit(EXIT_CODE)


def _end_if_orphaned(parent_pid: int, end=_exit) -> None:
    if _orphaned(parent_pid):
        end()


def _set_death_signal(parent_pid: int, end=_exit) -> bool:
    """Arm ``PR_SET_PDEATHSIG`` (Linux, main thread only) to call ``end`` once orphaned; True if armed."""
    if not sys.platform.startswith("linux") or _DEATH_SIGNAL is None:
        return False
    if threading.current_thread() is not threading.main_thread():
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        signal.signal(_DEATH_SIGNAL, lambda _signum, _frame: _end_if_orphaned(parent_pid, end))
        if libc.prctl(_PR_SET_PDEATHSIG, int(_DEATH_SIGNAL), 0, 0, 0) != 0:
            log.debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
            return False
    except (OSError, AttributeError, ValueError) as exc:  # pragma: no cover - exotic libc
        log.debug("no parent-death signal: %s", exc)
        return False
    return True


def _watchdog(parent_pid: int, interval_s: float) -> None:
    while True:
        time.sleep(interval_s)
        _end_if_orphaned(parent_pid)


def die_with_parent(parent_pid: int | None = None, *, interval_s: float = WATCHDOG_INTERVAL_S) -> None:
    """End this process when its parent process ends (parent-death signal plus a watchdog thread).

    Args:
        parent_pid: the parent's process id, read by the parent and passed in (``os.getpid()`` in
            the parent); ``None``: the process that started this one, as ``multiprocessing``
            recorded it at the start (not ``os.getppid()`` now: the parent may be gone already).
        interval_s: watchdog polling period, s.
    """
    if parent_pid is None:
        starter = multiprocessing.parent_process()
        parent_pid = starter.pid if starter is not None and starter.pid is not None else os.getppid()
    parent = int(parent_pid)
    _set_death_signal(parent)
    _end_if_orphaned(parent)  # the parent may have died before the signal was armed
    threading.Thread(target=_watchdog, args=(parent, interval_s), name="cop-parent-watchdog", daemon=True).start()


def run_with_parent(cmd: list[str], *, timeout_s: float, interval_s: float = 0.2) -> subprocess.CompletedProcess:
    """Run the program ``cmd`` (output captured) so that it and every process it starts end with
    this process, even after ``SIGKILL`` of this process, and on the timeout.

    POSIX only (a process group); elsewhere a plain :func:`subprocess.run`.

    Raises:
        subprocess.CalledProcessError: the program failed (its output attached).
        subprocess.TimeoutExpired: it ran longer than ``timeout_s`` (the group is killed).
    """
    if os.name != "posix":
        return subprocess.run(cmd, check=True, capture_output=True, timeout=timeout_s)
    guard = [sys.executable, "-m", "cop_app.lifetime", str(os.getpid()), str(interval_s), *cmd]
    proc = subprocess.Popen(guard, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except BaseException:  # the timeout, or an interrupt: nothing of the group may outlive the call
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.communicate()
        raise
    if proc.returncode:
        raise subprocess.CalledProcessError(proc.returncode, cmd, out, err)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def _guard(parent_pid: int, interval_s: float, cmd: list[str]) -> int:
    """The guard of :func:`run_with_parent` (its own process group): runs ``cmd`` and kills the group
    (the program, its children, the guard) once the parent is gone; returns the program's status."""

    def end_group() -> None:
        os.killpg(0, signal.SIGKILL)

    _set_death_signal(parent_pid, end_group)
    _end_if_orphaned(parent_pid, end_group)
    child = subprocess.Popen(cmd)
    while True:
        try:
            return child.wait(timeout=interval_s)
        except subprocess.TimeoutExpired:
            _end_if_orphaned(parent_pid, end_group)


if __name__ == "__main__":  # python -m cop_app.lifetime PARENT_PID INTERVAL_S PROGRAM [ARGS...]
    sys.exit(_guard(int(sys.argv[1]), float(sys.argv[2]), sys.argv[3:]))
