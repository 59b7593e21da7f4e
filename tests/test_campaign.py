"""Tests of the evaluation campaign (``cop_app.evaluation.campaign``) and its findings/report (``cop_app.evaluation.report``).

A tiny campaign (demo preset, 2 targets in the demo's box, 20 evaluations per optimisation) is run once
per module on the local process pool and checked against the golden summary in
``tests/golden/campaign_demo.json``; regenerate that file with :func:`write_golden` (``python
tests/test_campaign.py``) after a deliberate change of the numerics (and bump ``MODEL_VERSION``).

Golden tolerances: objective values, utopia and nadir rtol 1e-6; tracking medians rtol 1e-6; estimation
medians rtol 1e-5 (the EKF is a long nonlinear recursion). Measured margin: the same campaign with the
generated C rebuilt at ``COP_STUDIO_CFLAGS=-O0`` (no FMA, no ``-march=native``) differs from the golden
default-flag (then ``-O2 -march=native``) numbers by at most 4e-14 (F), 2e-13 (tracking) and 2e-14 (estimation), relative;
a change of the model, the optimiser, the seeds or the evaluation moves them by far more. Same-machine
reruns (other processes, a Dask worker) are compared at rtol 1e-10.
"""

from __future__ import annotations

import html
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from cop_app.config import PresetError, load_preset
from cop_app.core.flight import get_flight
from cop_app.evaluation import campaign
from cop_app.evaluation import findings as fnd
from cop_app.evaluation import monte_carlo as evaluation
from cop_app.io.store import ResultStore
from cop_app.planning import pipeline

GOLDEN = Path(__file__).resolve().parent / "golden" / "campaign_demo.json"
REPO_ROOT = Path(__file__).resolve().parents[1]
N_TARGETS, SEED = 2, 7
RTOL_F, RTOL_TRACKING, RTOL_ESTIMATION = 1e-6, 1e-6, 1e-5


def tiny_preset():
    """The demo preset, campaign targets inside its box, fewer evaluations per optimisation."""
    return load_preset("demo").with_changes(
        planning={"max_evals": 20, "precondition_max_evals": 10},
        trajectory={"target_low": [1.0, 0.5, 0.0], "target_high": [2.5, 2.0, 1.0]},
    )


def summarise(entries) -> list[dict]:
    """The golden numbers of a campaign: per target F of every stage, utopia, nadir, statuses, the COP
    filter verdict, tracking medians per kind and level, estimation medians per kind."""
    out = []
    for e in entries:
        out.append(
            {
                "index": e.index,
                "target": e.target.tolist(),
                "F": {k: np.asarray(st.F, float).tolist() for k, st in e.stages.items()},
                "status": {k: st.result.status for k, st in e.stages.items()},
                "utopia": e.utopia.tolist(),
                "nadir": e.nadir.tolist(),
                "cop_accepted": e.cop_accepted,
                "tracking_median_m": {
                    k: {f"{lv:g}": float(np.nanmedian(e.tracking_errors(k, lv))) for lv in e.levels}
                    for k in e.evaluations
                },
                "estimation_median_rel_std": {
                    k: np.nanmedian(e.estimation_std(k), axis=0).tolist() for k in e.evaluations
                },
            }
        )
    return out


def compare(actual: list[dict], expected: list[dict], rtol_f=RTOL_F, rtol_tr=RTOL_TRACKING, rtol_est=RTOL_ESTIMATION):
    assert len(actual) == len(expected)
    for a, b in zip(actual, expected, strict=True):
        where = f"target {b['index']}"
        assert a["index"] == b["index"]
        np.testing.assert_allclose(a["target"], b["target"], rtol=1e-12, err_msg=where)
        assert a["status"] == b["status"], where
        assert a["cop_accepted"] == b["cop_accepted"], where
        assert set(a["F"]) == set(b["F"]), where
        for k in b["F"]:
            np.testing.assert_allclose(a["F"][k], b["F"][k], rtol=rtol_f, err_msg=f"{where} F[{k}]")
        np.testing.assert_allclose(a["utopia"], b["utopia"], rtol=rtol_f, err_msg=f"{where} utopia")
        np.testing.assert_allclose(a["nadir"], b["nadir"], rtol=rtol_f, err_msg=f"{where} nadir")
        for k in b["tracking_median_m"]:
            for lv in b["tracking_median_m"][k]:
                np.testing.assert_allclose(
                    a["tracking_median_m"][k][lv],
                    b["tracking_median_m"][k][lv],
                    rtol=rtol_tr,
                    err_msg=f"{where} tracking {k} {lv}",
                )
        for k in b["estimation_median_rel_std"]:
            np.testing.assert_allclose(
                a["estimation_median_rel_std"][k],
                b["estimation_median_rel_std"][k],
                rtol=rtol_est,
                err_msg=f"{where} estimation {k}",
            )


def write_golden(path: Path = GOLDEN) -> None:
    """Regenerate the golden summary (run from the repository root: ``python tests/test_campaign.py``)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        result = campaign.run_campaign(tiny_preset(), targets=N_TARGETS, seed=SEED, workers=0, out_dir=Path(tmp))
    assert result.status == "complete", result.failures
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "about": "tests/test_campaign.py::write_golden: demo preset, 2 targets, max_evals 20",
        "targets": N_TARGETS,
        "seed": SEED,
        "entries": summarise(result.entries),
    }
    path.write_text(json.dumps(doc, indent=1) + "\n")


def _golden() -> list[dict]:
    if not GOLDEN.is_file():
        pytest.fail(f"{GOLDEN} is missing: generate it with tests/test_campaign.py::write_golden")
    return json.loads(GOLDEN.read_text())["entries"]


@pytest.fixture(scope="module")
def preset(demo_flight):
    # demo_flight builds the compiled libraries once, before any worker process needs them
    return tiny_preset()


@pytest.fixture(scope="module")
def pool_campaign(preset, tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign-pool")
    events = []
    result = campaign.run_campaign(preset, targets=N_TARGETS, seed=SEED, workers=2, out_dir=out, progress=events.append)
    return result, events


# ------------------------------------------------------------------------------------------------ targets
def test_campaign_targets_are_seeded_uniform_in_the_target_box(preset) -> None:
    t = campaign.campaign_targets(preset, 50, seed=3)
    assert t.shape == (50, 4)
    np.testing.assert_array_equal(t, campaign.campaign_targets(preset, 50, seed=3))
    np.testing.assert_array_equal(t[:5], campaign.campaign_targets(preset, 5, seed=3))  # prefix property
    assert not np.array_equal(t, campaign.campaign_targets(preset, 50, seed=4))
    lo, hi = np.array(preset.trajectory.target_low), np.array(preset.trajectory.target_high)
    assert np.all(t[:, :3] >= lo) and np.all(t[:, :3] <= hi) and np.all(t[:, 3] == 0.0)
    paper = load_preset("paper")  # the paper's box: (U(2,5), U(2,5), U(-0.5,1)) m
    tp = campaign.campaign_targets(paper, 20, seed=0)
    assert tp[:, :2].min() >= 2 and tp[:, :2].max() <= 5 and tp[:, 2].min() >= -0.5 and tp[:, 2].max() <= 1


def test_campaign_targets_outside_the_box_name_the_keys() -> None:
    # the paper's target box U(2,5) reaches beyond the demo's admissible box (x, y <= 3)
    demo = load_preset("demo").with_changes(trajectory={"target_low": [2.0, 2.0, -0.5], "target_high": [5.0, 5.0, 1.0]})
    with pytest.raises(PresetError, match="trajectory.target_low"):
        campaign.campaign_targets(demo, 20, seed=0)
    with pytest.raises(PresetError, match="positive integer"):
        campaign.campaign_targets(demo, 0, seed=0)


# ------------------------------------------------------------------------------------------------ golden
def test_pool_campaign_reproduces_the_golden_summary(pool_campaign) -> None:
    result, _ = pool_campaign
    assert result.status == "complete", result.failures
    assert result.computed == list(range(N_TARGETS)) and result.loaded == []
    compare(summarise(result.entries), _golden())


def test_pool_campaign_stores_every_stage_and_the_evaluation_blob(pool_campaign, preset) -> None:
    result, events = pool_campaign
    with ResultStore(result.paths["store"]) as store:
        for e in result.entries:
            assert e.problem_key == campaign.target_problems(preset, result.targets, SEED)[e.index].problem_key()
            assert set(store.list_stages(e.problem_key)) == set(pipeline.STAGES)
            blob = store.get_blob(e.problem_key, campaign.EVAL_BLOB)
            assert blob is not None and blob["evaluation_key"] == campaign.evaluation_key(preset)
            np.testing.assert_array_equal(store.get_stage(e.problem_key, "cop")["result"]["z"], e.stages["cop"].z)
    # progress: start, per-stage messages from the workers, one "computed" per target, finished
    kinds = [p.event for p in events]
    assert kinds[0] == "start" and kinds[-1] == "finished" and kinds.count("computed") == N_TARGETS
    assert any(
        p.event == "stage" and any(" " in s and s.split()[0] in pipeline.STAGES for s in p.running.values())
        for p in events
    ), "no stage progress came back from the workers"
    assert events[-1].done == N_TARGETS and events[-1].running == {}


def test_u_sis_and_convergence_histories_are_consistent(pool_campaign) -> None:
    result, _ = pool_campaign
    for e in result.entries:
        for name, st in e.stages.items():
            assert e.u_sis(st.F) == pytest.approx(e.plan_u_sis[name], rel=1e-12)  # the filter's measure
        hist = fnd.convergence_histories([e])
        # with rho = 1e-4 the SIS run's own utility is U_SIS: its history must come back unchanged
        np.testing.assert_allclose(hist["sis"][0]["sis"], e.stages["sis"].result.history["U"], rtol=1e-12)
        np.testing.assert_array_equal(hist["e2log"][0]["e2log"], e.stages["e2log"].result.history["F_E2LOG"])
        np.testing.assert_array_equal(hist["cop"][0]["cop"], e.stages["cop"].result.history["U"])
        assert hist["sis"][0]["sis"][0] == pytest.approx(e.u_sis(e.stages["init"].F), rel=1e-9)  # starts at INIT


def test_two_targets_of_one_campaign_get_different_initial_trajectories(pool_campaign, preset) -> None:
    result, _ = pool_campaign
    e0, e1 = result.entries[:2]
    assert e0.init_seed == campaign.init_seed(SEED, 0) and e1.init_seed == campaign.init_seed(SEED, 1)
    assert e0.init_seed != e1.init_seed
    problems = campaign.target_problems(preset, result.targets, SEED)
    assert [p.planning.seed for p in problems[:2]] == [e0.init_seed, e1.init_seed]
    # the random draws differ by the seed alone: the same target with the two seeds draws other way-points
    flight = get_flight(preset)
    same_target = [p.with_changes(trajectory={"target": list(problems[0].trajectory.target)}) for p in problems[:2]]
    _, x_a = pipeline.initial_guess(same_target[0], flight)
    _, x_b = pipeline.initial_guess(same_target[1], flight)
    assert np.max(np.abs(x_a - x_b)) > 0.05
    # and the stored INITs (after preconditioning) differ in the interior way-points
    n_wp = e0.stages["init"].z.size - 3
    assert np.max(np.abs(e0.stages["init"].z[:n_wp] - e1.stages["init"].z[:n_wp])) > 1e-3
    # recorded in the results
    doc = json.loads(result.paths["results"].read_text())
    assert [r["init_seed"] for r in doc["entries"]] == [e.init_seed for e in result.entries]
    assert doc["per_target_init"] is True
    # the old behaviour stays available: one seed for all
    shared = campaign.target_problems(preset, result.targets, SEED, per_target_init=False)
    assert {p.planning.seed for p in shared} == {preset.planning.seed}


def test_rejected_cop_is_reported_beside_the_accepted(pool_campaign) -> None:
    result, _ = pool_campaign
    stats = fnd.statistics(result.entries)
    accepted = [e for e in result.entries if e.cop_accepted]
    assert stats["targets"]["cop"] == len(accepted)
    for lv in stats["levels"]:
        pooled = np.concatenate([e.tracking_errors("cop", lv) for e in accepted]) if accepted else np.zeros(0)
        np.testing.assert_array_equal(fnd.pooled_tracking(result.entries, "cop", lv), pooled)
    rows = fnd.per_target_rows(result.entries)
    for e, r in zip(result.entries, rows, strict=True):
        assert r["cop_accepted"] == e.cop_accepted
        d = e.distance["cop"]
        assert 1 <= d["iterate"] <= d["evaluations"] == len(e.stages["cop"].result.history["U"])
        np.testing.assert_array_equal(e.stages["cop"].result.history["z"][d["iterate"] - 1], e.stages["cop"].z)
        assert e.distance["init"]["scaled"] == 0.0 and d["scaled"] > 0


@pytest.mark.parametrize(
    ("argv", "optimizer", "mode", "per_target"),
    [
        ([], "gradient", "paper", True),
        (["--optimizer", "cobyla", "--cop-mode", "constrained"], "cobyla", "constrained", True),
        (["--cop-mode", "paper", "--shared-init"], "gradient", "paper", False),
    ],
)
def test_campaign_command_sets_the_optimizer_and_the_cop_mode(
    argv, optimizer, mode, per_target, tmp_path, monkeypatch
) -> None:
    from cop_app import cli

    seen = {}

    def fake_run(preset, **kw):
        seen.update(preset=preset, **kw)
        return campaign.CampaignResult(
            preset, np.zeros((0, 4)), 0, 0, None, [], [], fnd.findings([]), 0.0, {"report": tmp_path}, "complete"
        )

    monkeypatch.setattr(campaign.cli, "run_campaign", fake_run)  # where the command looks it up
    rc = cli.main(["campaign", "--preset", "demo", "--no-store", "--out", str(tmp_path), *argv])
    assert rc == 0
    assert seen["preset"].planning.optimizer == optimizer and seen["preset"].planning.cop_mode == mode
    assert seen["per_target_init"] is per_target
    with pytest.raises(SystemExit) as exc:  # argparse names the option and its choices
        cli.main(["campaign", "--cop-mode", "sometimes", "--no-store"])
    assert exc.value.code == 2


# ------------------------------------------------------------------------------------------------ outputs
def test_report_holds_every_figure_and_the_findings_table(pool_campaign) -> None:
    result, _ = pool_campaign
    page = result.paths["report"].read_text()
    for i in range(4):
        assert f'id="cop-fig-{i}"' in page
    for heading in ("Fig. 3", "Fig. 4", "Fig. 5", "Pareto"):
        assert heading in page
    assert page.count("plotly.js v") == 1 and '<script src="http' not in page  # inlined once, no network
    assert '<table class="findings">' in page
    table = page.split('<table class="findings">')[1].split("</table>")[0]
    assert table.count("<tr>") == 6  # header + F1..F5
    for f in result.findings:
        assert f">{f.id}<" in table and f">{f.verdict}<" in table and html.escape(f.rule) in table
        assert any(ch.isdigit() for ch in f.statement)
    assert "median [mm]" in page and "median σ(kf)/kf" in page
    assert [f.id for f in result.findings] == ["F1", "F2", "F3", "F4", "F5"]


def test_results_json_and_csv_tables(pool_campaign, preset) -> None:
    result, _ = pool_campaign
    doc = json.loads(result.paths["results"].read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert doc["targets"] == N_TARGETS and doc["wall_time_s"] > 0 and len(doc["entries"]) == N_TARGETS
    e0 = doc["entries"][0]
    for key in (
        "target",
        "F",
        "utopia",
        "nadir",
        "statuses",
        "cop_accepted",
        "tracking_median_m",
        "estimation_median_rel_std",
        "wall_time_s",
        "U_SIS",
    ):
        assert key in e0
    assert [f["id"] for f in doc["findings"]] == ["F1", "F2", "F3", "F4", "F5"]
    kinds, levels = len(campaign.EVALUATED_KINDS), len(preset.evaluation.levels)
    tracking = result.paths["tracking"].read_text().splitlines()
    assert tracking[0] == "target,kind,level,flight,error_m,cop_accepted"
    assert len(tracking) - 1 == N_TARGETS * kinds * levels * preset.evaluation.flights
    est = result.paths["estimation"].read_text().splitlines()
    assert est[0].startswith("target,kind,run,rel_std_kf,rel_std_km,rel_err_kf,rel_err_km")
    assert len(est) - 1 == N_TARGETS * kinds * preset.estimation.runs
    # the CSV holds the very numbers of the entries
    row = tracking[1].split(",")
    e = result.entries[0]
    assert float(row[4]) == e.tracking_errors(row[1], float(row[2]))[int(row[3])]


def test_findings_are_computed_from_the_numbers(pool_campaign) -> None:
    result, _ = pool_campaign
    entries = result.entries
    stats = fnd.statistics(entries)
    f = {x.id: x for x in fnd.findings(entries)}
    # F2 by hand from the pooled flights
    for lv in stats["levels"]:
        med = {k: np.nanmedian(fnd.pooled_tracking(entries, k, lv)) for k in ("sis", "cop", "e2log")}
        assert f["F2"].numbers[f"{lv:g}"]["sis"] == pytest.approx(med["sis"])
    holds = all(
        f["F2"].numbers[f"{lv:g}"]["sis"] < f["F2"].numbers[f"{lv:g}"]["cop"] < f["F2"].numbers[f"{lv:g}"]["e2log"]
        for lv in stats["levels"]
    )
    assert f["F2"].reproduced == holds
    assert f["F4"].numbers["accepted"] == sum(e.cop_accepted for e in entries)
    n_raise = sum(e.stages["sis"].F[2] > e.stages["init"].F[2] for e in entries)
    assert f["F1"].numbers["sis_raises_e2log"] == n_raise
    assert fnd.findings([])[0].reproduced is False


def test_a_failing_target_is_reported_not_raised(pool_campaign, preset, tmp_path, monkeypatch) -> None:
    result, _ = pool_campaign
    real = campaign.compute_target
    calls = []

    def flaky(preset_dict, target, index=0, known_stages=None, channel=None):
        calls.append(index)
        if index == 2:
            raise RuntimeError("simulated worker failure")
        return real(preset_dict, target, index, known_stages, channel)

    monkeypatch.setattr(campaign.executors, "compute_target", flaky)  # where the executors look it up
    with ResultStore(result.paths["store"]) as store:  # targets 0 and 1 are in it already
        partial = campaign.run_campaign(preset, targets=3, seed=SEED, workers=0, out_dir=tmp_path, store=store)
    assert calls == [2]  # nothing finished was recomputed
    assert partial.status == "partial" and partial.loaded == [0, 1] and partial.computed == []
    assert [(f.index, "simulated worker failure" in f.message) for f in partial.failures] == [(2, True)]
    assert "failed: RuntimeError: simulated worker failure" in partial.paths["report"].read_text()
    assert json.loads(partial.paths["results"].read_text())["failures"][0]["index"] == 2


# ------------------------------------------------------------------------------------------------ resume
_KILL_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from cop_app.evaluation import campaign
    from cop_app.config import preset_from_dict
    from cop_app.io.store import ResultStore

    def stall(p):
        # hold the coordinator in the middle of target 1 (after its SIS stage began) until killed
        if p.index == 1 and p.running.get(1, "").startswith("sis"):
            time.sleep(600)

    preset = preset_from_dict(json.loads(sys.argv[1]))
    campaign.run_campaign(preset, targets=3, seed=int(sys.argv[2]), workers=0, out_dir=Path(sys.argv[3]),
                          store=ResultStore(sys.argv[4]), progress=stall)
    """
)


def _blob_times(path: Path) -> dict[str, float]:
    """problem key -> write time of its evaluation blob, read with plain sqlite3 (independent of the store)."""
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return dict(conn.execute("SELECT key, updated FROM blobs WHERE name = ?", (campaign.EVAL_BLOB,)).fetchall())
    except sqlite3.OperationalError:  # the store is still being created
        return {}
    finally:
        conn.close()


def test_killed_campaign_resumes_without_recomputing_finished_targets(preset, tmp_path) -> None:
    store_path, out = tmp_path / "store.sqlite", tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_SCRIPT, json.dumps(preset.to_dict()), str(SEED), str(out), str(store_path)],
        env=env,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    keys = [p.problem_key() for p in campaign.target_problems(preset, campaign.campaign_targets(preset, 3, SEED), SEED)]
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
            assert time.monotonic() < deadline, "the first target never reached the store"
            if store_path.exists() and keys[0] in _blob_times(store_path):
                break
            time.sleep(0.05)
        time.sleep(1.0)  # let the coordinator run into target 1 (it stalls there)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    before = _blob_times(store_path)
    assert keys[0] in before and keys[1] not in before and keys[2] not in before
    with ResultStore(store_path) as store:
        assert store.list_stages(keys[1]) == []  # nothing half-written of the target in flight
        events = []
        result = campaign.run_campaign(
            preset, targets=3, seed=SEED, workers=0, out_dir=out, store=store, progress=events.append
        )
    assert result.status == "complete"
    assert [p.index for p in events if p.event == "loaded"] == [0]
    assert sorted(p.index for p in events if p.event == "computed") == [1, 2]
    assert result.loaded == [0] and result.computed == [1, 2]
    after = _blob_times(store_path)
    assert after[keys[0]] == before[keys[0]]  # the finished target's row was not rewritten
    # a third process, the same numbers: targets 0 and 1 are the golden campaign's (prefix property)
    compare(summarise(result.entries[:N_TARGETS]), _golden())


# ------------------------------------------------------------------------------------------------ Dask
def test_dask_local_cluster_matches_the_local_pool(pool_campaign, preset, tmp_path) -> None:
    distributed = pytest.importorskip("distributed")
    pool_result, _ = pool_campaign
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        events = []
        result = campaign.run_campaign(
            preset,
            targets=N_TARGETS,
            seed=SEED,
            scheduler=cluster.scheduler_address,
            out_dir=tmp_path,
            progress=events.append,
        )
    assert result.status == "complete", result.failures
    compare(summarise(result.entries), summarise(pool_result.entries), rtol_f=1e-10, rtol_tr=1e-10, rtol_est=1e-10)
    assert any(p.event == "stage" and p.running for p in events)


def test_unreachable_scheduler_is_a_clear_error(preset, tmp_path, monkeypatch) -> None:
    pytest.importorskip("distributed")
    monkeypatch.setattr(campaign.executors, "DASK_CONNECT_TIMEOUT_S", 2.0)
    with pytest.raises(campaign.CampaignError, match="scheduler"):
        campaign.run_campaign(preset, targets=1, scheduler="tcp://127.0.0.1:9", out_dir=tmp_path)


# ------------------------------------------------------------------------------------------------ statistics
def test_zero_perturbation_gives_the_nominal_error_and_errors_grow_with_the_level(pool_campaign, preset) -> None:
    result, _ = pool_campaign
    e = result.entries[0]
    p = preset.with_changes(evaluation={"levels": [0.0, 0.01, 0.05]})
    problem = pipeline.problem_for(p, e.target)
    z, start = e.stages["init"].z, np.asarray(preset.trajectory.start, float)
    # independent oracle: the nominal flight's states and reference, trapezoid over t
    nom = get_flight(problem).nominal(z, start, e.target)
    err = np.linalg.norm(nom["Z"][0:3] - nom["REF"][0:3], axis=0)
    expected = np.trapezoid(err, nom["t"]) / preset.trajectory.duration_s
    zero = evaluation.tracking(problem, z, e.target, 0.0)
    np.testing.assert_array_equal(zero.perturbations, 0.0)
    np.testing.assert_allclose(zero.errors, expected, rtol=1e-9)
    medians = [np.median(evaluation.tracking(problem, z, e.target, lv).errors) for lv in (0.0, 0.01, 0.05)]
    assert medians[0] < medians[1] < medians[2], medians
    # the campaign's own numbers at 1 % and 5 % are those of evaluation.tracking
    np.testing.assert_array_equal(
        e.tracking_errors("init", 0.05), evaluation.tracking(problem, z, e.target, 0.05).errors
    )


if __name__ == "__main__":
    write_golden()
    sys.stdout.write(f"wrote {GOLDEN}\n")


# ------------------------------------------------------------------------------------------------ progress drain
class _FlakyQueue:
    """A task queue whose first ``fail`` reads raise, then hands out ``messages`` once."""

    def __init__(self, fail: int, messages=()):
        self.fail, self.messages, self.reads = fail, list(messages), 0

    def get(self, timeout=None):
        import queue

        self.reads += 1
        if self.reads <= self.fail:
            raise OSError("connection to the queue lost")
        if self.messages:
            return self.messages.pop(0)
        raise queue.Empty


def test_the_progress_drain_retries_a_bounded_number_of_times_and_logs_each(monkeypatch, caplog):
    from cop_app.evaluation.campaign import progress
    from cop_app.evaluation.campaign.results import PhaseMessage

    monkeypatch.setattr(progress, "DRAIN_RETRIES", 3)
    monkeypatch.setattr(progress, "DRAIN_RETRY_WAIT_S", 0.01)
    tracker = progress.Tracker(1, None)
    with caplog.at_level("WARNING", logger=progress.__name__):
        drain = progress.Drain(_FlakyQueue(fail=10**6), tracker)
        drain.thread.join(timeout=10.0)
    assert not drain.thread.is_alive() and drain.given_up
    retries = [r for r in caplog.records if "retry" in r.getMessage()]
    assert [r.getMessage().split("retry ")[1].split(" in")[0] for r in retries] == ["1 of 3", "2 of 3", "3 of 3"]
    assert any(r.levelname == "ERROR" and "4 times in a row" in r.getMessage() for r in caplog.records)

    # a queue that recovers: the count starts again and its messages arrive
    tracker.update("stage", 0, running="queued")
    source = _FlakyQueue(fail=3, messages=[PhaseMessage(0, "evaluation")])
    drain = progress.Drain(source, tracker)
    deadline = time.monotonic() + 10.0
    while tracker.running.get(0) != "evaluation" and time.monotonic() < deadline:
        time.sleep(0.01)
    drain.close()
    assert tracker.running[0] == "evaluation" and not drain.given_up
