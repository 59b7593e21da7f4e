"""Tests of the pure plot builders in ``cop_app.evaluation.plots`` and of the generated quadrotor mesh."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
import plotly.io as pio
import pytest

from cop_app.evaluation import plots

REPO_ROOT = Path(__file__).resolve().parents[1]
GLB_PATH = REPO_ROOT / "static" / "quadrotor.glb"


def _mean_and_band(fig: go.Figure, cost_label: str, xaxis: str = "x") -> tuple[np.ndarray, np.ndarray]:
    """The mean line of a cost in a subplot, and its band trace's y (upper half then lower reversed)."""
    traces = [t for t in fig.data if t.xaxis == xaxis]
    for i, tr in enumerate(traces):
        if tr.name == cost_label and tr.fill is None:
            return np.asarray(tr.y, dtype=float), np.asarray(traces[i - 1].y, dtype=float)
    raise AssertionError(f"no mean trace {cost_label!r} in {xaxis}")


def _assert_compact_white(fig: go.Figure) -> None:
    assert fig.layout.template == pio.templates["plotly_white"]
    assert 340 <= fig.layout.height <= 460


# ----------------------------------------------------------------------------------------------- kinds
def test_kind_constants_are_consistent() -> None:
    assert plots.KIND_ORDER == ["init", "pi", "theta", "e2log", "sis", "cop"]
    assert set(plots.KIND_COLORS) == set(plots.KIND_ORDER) == set(plots.KIND_LABELS)
    assert plots.KIND_LABELS["pi"] == "Π-optimal"
    assert plots.sort_kinds(["point-10", "cop", "point-2", "init", "sis"]) == [
        "init",
        "sis",
        "cop",
        "point-2",
        "point-10",
    ]
    assert plots.kind_color("point-3") in plots.POINT_PALETTE
    assert plots.kind_color("point-3") == plots.kind_color("point-3")


# ---------------------------------------------------------------------------------------- convergence
def test_normalise_history_ratio_and_e2log_inverse() -> None:
    np.testing.assert_allclose(plots.normalise_history(np.array([4.0, 2.0, 1.0]), "sis"), [1.0, 0.5, 0.25])
    # F_E2LOG = -lambda_min: lambda 1 -> 2 -> 4 is an improvement, the normalised 1/lambda goes 1 -> 0.5 -> 0.25.
    np.testing.assert_allclose(plots.normalise_history(np.array([-1.0, -2.0, -4.0]), "e2log"), [1.0, 0.5, 0.25])
    # Losing observability (lambda shrinks) is > 1, i.e. worse, like the other costs.
    assert plots.normalise_history(np.array([-2.0, -1.0]), "e2log")[1] == pytest.approx(2.0)
    # lambda_min <= 0 has no inverse: NaN, not inf.
    out = plots.normalise_history(np.array([-1.0, 0.0, 0.5]), "e2log")
    assert out[0] == 1.0 and np.isnan(out[1:]).all()


def test_pad_histories_with_last_value() -> None:
    stack = plots.pad_histories([np.array([1.0, 2.0]), np.array([3.0, 4.0, 5.0, 6.0]), np.array([])])
    np.testing.assert_array_equal(stack, [[1, 2, 2, 2], [3, 4, 5, 6]])


def test_convergence_figure_known_statistics() -> None:
    # sis runs normalise to [1, .5, .5(pad)] and [1, 1, .5]; e2log runs to [1, .5] -> [1, .5, .5] and [1, 1, .25].
    histories = {
        "sis": [
            {"sis": np.array([2.0, 1.0]), "e2log": np.array([-1.0, -2.0])},
            {"sis": np.array([4.0, 4.0, 2.0]), "e2log": np.array([-2.0, -2.0, -8.0])},
        ],
        "e2log": [{"sis": np.array([1.0, 3.0]), "e2log": np.array([-1.0, -4.0])}],
        "cop": [{"sis": np.array([1.0, 0.5]), "e2log": np.array([-1.0, -2.0]), "cop": np.array([10.0, 5.0, 2.0])}],
    }
    fig = plots.convergence_figure(histories)
    # 3 subplots; sis: 2 costs, e2log: 2 costs, cop: 3 costs; each cost = band + mean.
    assert len(fig.layout.annotations) == 3
    assert [a.text for a in fig.layout.annotations] == ["E2LOG optimisation", "SIS optimisation", "COP optimisation"]
    assert len(fig.data) == 2 * (2 + 2 + 3)
    # Kinds in display order: e2log (x), sis (x2), cop (x3).
    mean, band = _mean_and_band(fig, plots.COST_LABELS["sis"], xaxis="x2")
    np.testing.assert_allclose(mean, [1.0, 0.75, 0.5])
    upper = band[: mean.size]
    lower = band[mean.size :][::-1]
    np.testing.assert_allclose(upper - mean, [0.0, 0.25, 0.0])
    np.testing.assert_allclose(mean - lower, [0.0, 0.25, 0.0])
    mean_e, _ = _mean_and_band(fig, plots.COST_LABELS["e2log"], xaxis="x2")
    np.testing.assert_allclose(mean_e, [1.0, 0.75, 0.375])
    mean_c, _ = _mean_and_band(fig, plots.COST_LABELS["cop"], xaxis="x3")
    np.testing.assert_allclose(mean_c, [1.0, 0.5, 0.2])
    # One legend entry per cost; the dotted reference line at 1 in every subplot.
    assert sorted(t.name for t in fig.data if t.showlegend is not False) == sorted(
        plots.COST_LABELS[c] for c in ("sis", "e2log", "cop")
    )
    assert [s.y0 for s in fig.layout.shapes] == [1.0, 1.0, 1.0]
    assert all(s.line.dash == "dot" for s in fig.layout.shapes)
    # stacked in one column (titles cannot run together), each subplot its own log y-axis with a unit
    assert fig.layout.xaxis.domain == fig.layout.xaxis3.domain
    assert fig.layout.yaxis.domain[0] > fig.layout.yaxis2.domain[1] > fig.layout.yaxis3.domain[1]
    for axis in (fig.layout.yaxis, fig.layout.yaxis2, fig.layout.yaxis3):
        assert axis.type == "log" and axis.title.text == "cost / initial [–]"
    assert fig.layout.template == pio.templates["plotly_white"]
    assert fig.layout.height >= 120 + 200 * 3
    assert plots.convergence_aspect(5) > plots.convergence_aspect(1)


def test_convergence_mean_starts_at_one_on_random_runs() -> None:
    rng = np.random.default_rng(0)
    runs = [
        {"sis": rng.uniform(1, 100) * rng.uniform(0.5, 1.5, n), "e2log": -rng.uniform(1e-3, 1.0, n)}
        for n in rng.integers(3, 30, size=8)
    ]
    mean, std = plots.convergence_statistics(runs, "sis")
    assert mean[0] == pytest.approx(1.0) and std[0] == pytest.approx(0.0)
    mean_e, _ = plots.convergence_statistics(runs, "e2log")
    assert mean_e[0] == pytest.approx(1.0)
    assert mean.size == max(len(r["sis"]) for r in runs)
    empty_mean, empty_std = plots.convergence_statistics(runs, "cop")
    assert empty_mean.size == 0 and empty_std.size == 0


# ------------------------------------------------------------------------------------------ box plots
def test_tracking_box_figure_layout_and_float32() -> None:
    rng = np.random.default_rng(1)
    errors = {
        kind: {0.01: rng.uniform(0, 0.1, 30), 0.05: rng.uniform(0, 0.3, 30)} for kind in ("cop", "init", "sis", "e2log")
    }
    fig = plots.tracking_box_figure(errors)
    assert [a.text for a in fig.layout.annotations] == ["±1 %", "±5 %"]
    assert len(fig.data) == 8
    assert all(isinstance(t, go.Box) for t in fig.data)
    first = [t for t in fig.data if t.xaxis == "x"]
    assert [t.name for t in first] == ["INIT", "E2LOG", "SIS", "COP"]
    assert all(np.asarray(t.y).dtype == np.float32 for t in fig.data)
    assert first[0].marker.color == plots.KIND_COLORS["init"]
    assert '"dtype":"f4"' in fig.to_json()
    np.testing.assert_allclose(first[3].y, errors["cop"][0.01].astype(np.float32))
    assert sum(t.showlegend is not False for t in fig.data) == 4
    _assert_compact_white(fig)


def test_estimation_box_figure_two_log_subplots() -> None:
    rng = np.random.default_rng(2)
    stds = {k: rng.uniform(1e-3, 1e-1, (10, 2)) for k in ("init", "sis", "e2log", "cop")}
    fig = plots.estimation_box_figure(stds)
    assert len(fig.layout.annotations) == 2
    assert len(fig.data) == 8
    assert fig.layout.yaxis.type == "log" and fig.layout.yaxis2.type == "log"
    km = [t for t in fig.data if t.xaxis == "x2"]
    np.testing.assert_allclose(km[-1].y, stds["cop"][:, 1].astype(np.float32))
    assert np.asarray(km[-1].y).dtype == np.float32
    _assert_compact_white(fig)


# --------------------------------------------------------------------------------------------- pareto
def test_pareto_figure_customdata_axes_and_references() -> None:
    points = [
        {"label": "COP", "kind": "cop", "F": np.array([1.0, 2.0, -3.0]), "id": 7},
        {"label": "INIT", "kind": "init", "F": np.array([4.0, 5.0, -1.0]), "id": 1},
        {
            "label": "Point 12",
            "kind": "point-12",
            "F": np.array([2.0, 2.5, -2.0]),
            "id": 12,
            "weights": (0.2, 0.3, 0.5),
            "rho": 1e-3,
        },
        {"label": "Point 13", "kind": "point-13", "F": np.array([0.5, 2.5, -2.0]), "id": 13},
        {"label": "no id", "kind": "cop", "F": np.array([1.5, 2.5, -2.5])},
    ]
    utopia, nadir = np.array([0.5, 1.0, -4.0]), np.array([5.0, 6.0, -0.5])
    fig = plots.pareto_figure(points, utopia, nadir, axes=("F_Theta", "F_E2LOG"))
    assert [t.name for t in fig.data] == ["INIT", "COP", "points (id)", "utopia", "nadir"]
    cop = fig.data[1]
    assert list(cop.customdata) == [7, None]
    np.testing.assert_allclose(cop.x, [2.0, 2.5])
    np.testing.assert_allclose(cop.y, [-3.0, -2.5])
    user = fig.data[2]
    assert list(user.customdata) == [12, 13] and list(user.text) == ["12", "13"]  # one legend entry, ids as text
    assert list(user.marker.color) == [plots.kind_color("point-12"), plots.kind_color("point-13")]
    assert plots.kind_color("point-12") != plots.kind_color("point-13")
    assert all(c in plots.POINT_PALETTE for c in user.marker.color)
    assert all(s in cop.hovertext[0] for s in ("F_Π = 1 m·s", "F_Θ = 2 (rev/s)²·s", "F_E2LOG = -3"))
    assert "w = (0.20, 0.30, 0.50), ρ = 0.001" in user.hovertext[0]  # hover with w and rho
    # COP (1, 2, -3) dominates INIT, point 12 and the second COP row; point 13 (F_Π 0.5) is not dominated
    assert list(cop.marker.symbol) == ["star", "star-open"]
    assert "dominated" not in cop.hovertext[0] and "dominated by COP" in cop.hovertext[1]
    assert list(fig.data[0].marker.symbol) == ["circle-open"] and list(user.marker.symbol) == ["circle-open", "circle"]
    assert fig.data[3].marker.symbol == "star-open" and fig.data[4].marker.symbol == "x-open"
    assert (fig.data[3].x[0], fig.data[3].y[0]) == (1.0, -4.0)
    assert fig.layout.xaxis.title.text.startswith("F_Θ")
    _assert_compact_white(fig)
    assert len(plots.pareto_figure(points, None, None).data) == 3
    with pytest.raises(ValueError, match="F_Lambda"):
        plots.pareto_figure(points, None, None, axes=("F_Pi", "F_Lambda"))
    with pytest.raises(ValueError, match="scale"):
        plots.pareto_figure(points, utopia, nadir, scale="symlog")
    with pytest.raises(ValueError, match="utopia"):
        plots.pareto_figure(points, None, None, scale="normalised")


def test_pareto_figure_log_and_normalised_scales() -> None:
    points = [
        {"label": "COP", "kind": "cop", "F": np.array([1.0, 2.0, -3.0])},
        {"label": "E2LOG", "kind": "e2log", "F": np.array([8.0, 9.0, 0.5])},  # λ_min < 0: not on a log axis
        {
            "label": "Point 2",
            "kind": "point-2",
            "F": np.array([2.0, 4.0, -2.0]),
            "id": 2,
            "infeasible": "tilt_max_deg: 50° > 45°",
        },
    ]
    utopia, nadir = np.array([0.5, 1.0, -4.0]), np.array([8.0, 9.0, 0.5])
    fig = plots.pareto_figure(points, utopia, nadir, scale="log")
    assert fig.layout.xaxis.type == "log" and fig.layout.yaxis.type == "log"
    assert fig.layout.yaxis.title.text.startswith("λ_min = −F_E2LOG")
    ticks = list(fig.layout.yaxis.tickvals)  # own ticks spanning the drawn λ_min (2 and 3), no stray digits
    assert min(ticks) <= 2.0 * 1.1 and max(ticks) >= 3.0 / 1.1
    assert list(fig.layout.yaxis.ticktext) == plots.log_ticks(np.array([3.0, 2.0]))[1]
    cop = next(t for t in fig.data if t.name == "COP")
    assert (cop.x[0], cop.y[0]) == (1.0, 3.0)  # E2LOG drawn as λ_min = −F_E2LOG
    e2 = next(t for t in fig.data if t.name == "E2LOG")
    assert np.isnan(e2.y[0])
    assert any("1 point(s) with a value ≤ 0" in a.text for a in fig.layout.annotations)
    user = next(t for t in fig.data if t.name == "points (id)")
    assert list(user.marker.symbol) == ["x-thin-open"] and "infeasible" in user.hovertext[0]
    norm = plots.pareto_figure(points, utopia, nadir, scale="normalised")
    ref = {t.name: (t.x[0], t.y[0]) for t in norm.data if t.name in ("utopia", "nadir")}
    assert ref == {"utopia": (0.0, 0.0), "nadir": (1.0, 1.0)}
    cop = next(t for t in norm.data if t.name == "COP")
    np.testing.assert_allclose([cop.x[0], cop.y[0]], [(1.0 - 0.5) / 7.5, (-3.0 + 4.0) / 4.5])


@pytest.mark.parametrize(
    "lo, hi", [(3e-4, 6e-4), (1e-5, 3e-2), (0.02, 0.05), (2.0, 2.0), (1.0, 1230.0), (110.0, 180.0)]
)
def test_log_ticks_cover_the_data_with_readable_labels(lo, hi) -> None:
    values = np.geomspace(lo, hi, 17)
    tickvals, ticktext = plots.log_ticks(np.concatenate([values, [0.0, -1.0, np.nan]]))
    assert len(tickvals) == len(ticktext) >= 1
    assert all("μ" not in t and "e" not in t for t in ticktext)  # no SI prefixes, no "1e-3"
    sup = str.maketrans("⁻⁰¹²³⁴⁵⁶⁷⁸⁹", "-0123456789")

    def parse(text: str) -> float:  # independent reading of "4.6×10⁻⁴", "10⁻³", "0.03"
        if "10" in text and "×" in text:
            m, e = text.split("×10")
            return float(m) * 10.0 ** int(e.translate(sup))
        if text.startswith("10") and len(text) > 2 and text[2] in "⁻⁰¹²³⁴⁵⁶⁷⁸⁹":  # (str.isdigit is true for ³)
            return 10.0 ** int(text[2:].translate(sup))
        return float(text)

    np.testing.assert_allclose([parse(t) for t in ticktext], tickvals, rtol=0.06)
    if hi / lo >= 10:
        assert all(abs(np.log10(v) - round(np.log10(v))) < 1e-9 for v in tickvals)  # decades only
        assert min(tickvals) <= lo * 10 and max(tickvals) >= hi / 10
    else:
        assert min(tickvals) <= lo * 1.1 and max(tickvals) >= hi / 1.1  # spans the data
    assert plots.log_ticks(np.array([0.0, -2.0])) == ([], [])


def test_estimation_and_tracking_axes_say_what_they_show() -> None:
    rng = np.random.default_rng(3)
    fig = plots.estimation_box_figure({"cop": rng.uniform(4e-4, 5e-4, (10, 2))})
    assert fig.layout.yaxis.tickvals and all("μ" not in t for t in fig.layout.yaxis.ticktext)
    track = plots.tracking_box_figure({"cop": {0.01: rng.uniform(0, 0.1, 5)}})
    assert track.layout.yaxis.title.text == plots.TRACKING_AXIS_TITLE and "(1/T)" in plots.TRACKING_AXIS_TITLE


# ----------------------------------------------------------------------------------------- timeseries
def test_timeseries_figure() -> None:
    t = np.linspace(0.0, 20.0, 11)
    fig = plots.timeseries_figure(t, {"rotor 1": t * 2, "cop": t, "sis": -t}, "rotor speeds", "rotor speed [rev/s]")
    assert len(fig.data) == 3
    assert [tr.name for tr in fig.data] == ["rotor 1", "COP", "SIS"]
    assert fig.data[1].line.color == plots.KIND_COLORS["cop"]
    assert fig.layout.yaxis.title.text == "rotor speed [rev/s]"
    assert fig.layout.title.text == "rotor speeds"
    _assert_compact_white(fig)
    with pytest.raises(ValueError, match="bad"):
        plots.timeseries_figure(t, {"bad": t[:-1]}, "x", "y")


# --------------------------------------------------------------------------------------------- report
def test_figure_to_html_includes_plotlyjs_once_and_every_div() -> None:
    t = np.arange(5.0)
    figs = [(f"Figure {i} <x>", plots.timeseries_figure(t, {"a": t * i}, f"f{i}", "y [-]")) for i in range(3)]
    page = plots.figure_to_html(figs, "COP report", tables_html="<table id='summary'><tr><td>1</td></tr></table>")
    assert page.startswith("<!DOCTYPE html>")
    assert page.count("plotly.js v") == 1
    for i in range(3):
        assert f'id="cop-fig-{i}"' in page
        assert f"<h2>Figure {i} &lt;x&gt;</h2>" in page
    assert page.count('class="plotly-graph-div"') == 3
    assert "<table id='summary'>" in page
    assert "<script src=" not in page  # self-contained: no CDN


# ----------------------------------------------------------------------------------------------- mesh
def test_quadrotor_glb_exists_loads_and_has_the_right_size() -> None:
    trimesh = pytest.importorskip("trimesh")
    assert GLB_PATH.is_file()
    assert GLB_PATH.stat().st_size < 100_000
    scene = trimesh.load(GLB_PATH, force="scene")
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo[:2], [-0.23, -0.23], atol=0.01)
    np.testing.assert_allclose(hi[:2], [0.23, 0.23], atol=0.01)
    assert -0.03 < lo[2] < 0.0 < hi[2] < 0.04
    colors = {name: tuple(g.visual.material.baseColorFactor[:3]) for name, g in scene.geometry.items()}
    front = [n for n in colors if n.startswith("rotor_") and "front" in n]
    assert len(front) == 1 and colors[front[0]][0] > 150 and colors[front[0]][1] < 80
    # The front (red) rotor is the one at +x.
    front_centre = scene.geometry[front[0]].bounds.mean(axis=0)
    np.testing.assert_allclose(front_centre, [0.17, 0.0, 0.02], atol=1e-6)


def test_quadrotor_glb_is_up_to_date_with_its_script() -> None:
    pytest.importorskip("trimesh")
    spec = importlib.util.spec_from_file_location(
        "make_quadrotor_mesh", REPO_ROOT / "scripts" / "make_quadrotor_mesh.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.export_glb(module.build_quadrotor_scene()) == GLB_PATH.read_bytes()
