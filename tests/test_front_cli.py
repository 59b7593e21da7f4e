"""`cop-app front`: the sweep on the worker pool, its CSV, a kill in the middle and the resumed run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cop_app.cli import main
from cop_app.io.store import ResultStore
from cop_app.planning import front


def _sweep_ids(store_path: Path) -> set[int]:
    if not store_path.exists():
        return set()
    try:
        with ResultStore(store_path) as s:
            ids = set()
            for (key,) in s._query("SELECT DISTINCT key FROM points"):
                ids |= {p["id"] for p in s.list_points(key) if (p.get("front") or {}).get("origin") == "sweep"}
            return ids
    except Exception:  # noqa: BLE001 - the file may be in its first transaction
        return set()


def test_front_command_resumes_after_a_kill(tmp_path):
    store, out = tmp_path / "store.sqlite", tmp_path / "front.csv"
    cmd = [sys.executable, "-m", "cop_app.cli", "front", "--preset", "demo", "--store", str(store), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while len(_sweep_ids(store)) < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        before = _sweep_ids(store)
        assert proc.poll() is None and 3 <= len(before) < 14, f"{len(before)} points before the kill"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the command, its worker pool and its Manager
        proc.wait(30)
    assert not out.exists()
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert "sweep done, 0 lost" in rerun.stdout
    after = _sweep_ids(store)
    assert before <= after  # what was stored before the kill is kept, not recomputed ...
    assert len(after) == 14  # ... and the rest computed once: 15 grid points, SIS answers one
    table = front.read_front_csv(out.read_text())
    rho = 1e-4
    for w in front.simplex_grid(0.25):
        same = [p for p in table.points if p.rho == rho and front.same_weights(p.weights, w)]
        assert len(same) == 1, w
    assert {p.point_id for p in table.points if p.origin == "sweep"} == after
    assert np.isfinite(float(out.read_text().splitlines()[3].split()[2]))  # the hypervolume line
    # a third run answers everything from the store
    third = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert third.returncode == 0 and _sweep_ids(store) == after


def test_front_command_rejects_a_bad_step(capsys):
    assert main(["front", "--preset", "demo", "--step", "0.3", "--no-store"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --step") and "\n" not in err
    assert main(["front", "--preset", "demo", "--rho", "0.5", "--no-store"]) == 2
    assert "--rho" in capsys.readouterr().err
