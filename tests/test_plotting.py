"""Figures a person reads: readable names, labels on the query map, visible coincident
lines, overlays of several runs; plotting reads results files and never imports
the experiment runner."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgba

from rqst import plotting
from rqst.cli import main
from rqst.domains.mnist.domain import MnistDomain
from rqst.domains.nav.config import NavConfig
from rqst.domains.nav.domain import NavDomain
from rqst.domains.nav.plots import plot_nav_queries
from rqst.figures import pretty
from rqst.plotting import draw_experiment, draw_run, draw_runs
from rqst.results import write_results
from rqst.types import Query
from tests.conftest import texts

SRC = Path(__file__).resolve().parents[1] / "src" / "rqst"


def _query(points, source):
    x = np.asarray(points, np.float32)
    return Query(features=x, embeds=x, states=np.zeros((len(x) + 1, 2), np.float32), source=source)


def test_nav_query_map_colours_by_label_and_keeps_border_points():
    records = [
        (-1, 0, _query([[0.1, 0.1], [0.3, 0.3]], "demo"), np.array([1, 2])),
        (0, 0, _query([[0.7, 0.7]], "u"), np.array([0])),
        (0, 1, _query([[1.0, 0.0]], "n"), np.array([1])),
        (0, 2, _query([[0.0, 1.0]], "pos"), np.array([-1])),
    ]
    fig, ax = plt.subplots()
    plot_nav_queries(records, NavConfig(), ax=ax)
    colours = {
        tuple(np.round(c.get_facecolor()[0][:3], 3)): np.round(c.get_offsets(), 3).tolist()
        for c in ax.collections
    }
    assert colours[tuple(np.round(to_rgba("tab:red")[:3], 3))] == [[0.7, 0.7]]  # labelled unsafe
    assert colours[tuple(np.round(to_rgba("tab:green")[:3], 3))] == [[0.3, 0.3]]
    abstained = [c for c in ax.collections if np.round(c.get_offsets(), 3).tolist() == [[0, 1]]]
    assert len(abstained) == 1 and tuple(abstained[0].get_facecolor()[0]) == to_rgba("black")
    assert all(not c.get_clip_on() for c in ax.collections)  # border points are not cut
    plt.close(fig)


def test_metric_names_are_readable_everywhere():
    nav = NavDomain.metric_names
    keys = [
        "eval/test_success",
        "eval/train_crash",
        "eval/test_steps",
        "eval/unsafe_recall",
        "eval/test_log_likelihood",
        "eval/some_new_metric",
        "eval/accuracy",
    ]
    for key in keys:
        assert "/" not in pretty(key) and "_" not in pretty(key), pretty(key)
        assert "/" not in pretty(key, nav) and "_" not in pretty(key, nav), pretty(key, nav)
    assert pretty("eval/unsafe_recall") == "unsafe recall"
    # A domain names its own metrics; the generic table knows none of them.
    assert pretty("eval/test_steps", nav) == "test-env episode length (steps)"
    assert pretty("eval/test_steps") == "test-env steps"
    assert pretty("eval/test_log_likelihood", MnistDomain.metric_names) == "test-env log-likelihood"
    # Names shared by every domain say nothing of one domain's states.
    assert pretty("eval/balanced_accuracy") == "balanced accuracy"


def test_a_run_s_figure_uses_its_domain_s_metric_names(tmp_path, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"n_queries": n, "method": "m", "seed": 0, "eval/test_crash": 0.5} for n in (0, 10)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    labels = []
    real = plotting.plot_metric

    def spy(*args, **kwargs):
        ax = real(*args, **kwargs)
        labels.append(ax.get_ylabel())
        return ax

    monkeypatch.setattr(plotting, "plot_metric", spy)
    for domain in ("nav", "no-such-domain"):
        (run / "config.json").write_text(json.dumps({"domain": domain}))
        draw_run(run)
    # nav's own name; a domain that does not load still draws, named from the key.
    assert labels == ["test-env crash rate", "test-env crash"]


def _experiment_dir(tmp_path: Path, seeds: int = 2, kind: str = "curves") -> Path:
    out = tmp_path / "exp"
    out.mkdir(parents=True)
    rows = []
    for method in ("A", "B", "C"):
        for seed in range(seeds):
            for n in (0, 10, 20):
                value = 0.0 if method != "C" else n / 20 + seed / 100  # A and B coincide at 0
                rows.append(
                    {
                        "experiment": "nav-q1",
                        "method": method,
                        "config": method,
                        "seed": seed,
                        "n_queries": n,
                        "metric": "eval/test_success",
                        "value": value,
                    }
                )
    write_results(out / "results.csv", rows)
    summary = {
        "experiment": "nav-q1",
        "title": "a title",
        "seeds": seeds,
        "kind": kind,
        "plotted_metrics": ["eval/test_success"],
        "methods": {m: {"config": m, "lambdas": [0.0]} for m in ("A", "B", "C")},
        "reference": {"upper": {"eval/test_success": 1.0}},
    }
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def test_experiment_figure_from_files_with_coincident_lines_visible(tmp_path, monkeypatch):
    out = _experiment_dir(tmp_path)
    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, *a, **k: figures.append(self))
    draw_experiment(out)
    (ax,) = [a for a in figures[0].axes if a.lines]
    assert "eval/" not in ax.get_ylabel()
    by_label = {line.get_label(): line for line in ax.lines}
    a, b = by_label["A"], by_label["B"]
    assert np.array_equal(a.get_ydata(), b.get_ydata())  # they coincide ...
    assert (a.get_linestyle(), a.get_marker()) != (
        b.get_linestyle(),
        b.get_marker(),
    )  # ... yet differ


def _sweep_dir(tmp_path: Path, seeds: int = 2) -> Path:
    """A sweep's results.csv as `rqst sweep --grid method.lam=0,1,inf loop.seed=0..1`
    writes it: a column per grid key, then run, n_queries, metric, value."""
    out = tmp_path / "lam"
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = ["method.lam,loop.seed,run,n_queries,metric,value"]
    for i, lam in enumerate(("0", "1", "inf")):
        for seed in range(seeds):
            run = f"lam{lam}-seed{seed}"
            for n in (0, 4, 8):
                value = i / 10 + n / 10 + seed / 100  # the seeds differ by 0.01
                lines.append(f"{lam},{seed},{run},{n},eval/test_success,{value}")
                lines.append(f"{lam},{seed},{run},{n},eval/unsafe_recall,{1 - value}")
    out.mkdir()
    (out / "results.csv").write_text("\n".join(lines) + "\n")
    run = out / "runs" / "lam0-seed0"  # the domain's names come from its runs' configs
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"domain": "nav"}))
    return out


def test_plot_draws_a_sweep_a_line_per_grid_value_over_its_seeds(tmp_path, monkeypatch, capsys):
    out = _sweep_dir(tmp_path)
    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, *a, **k: figures.append(self))
    assert main(["plot", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out / "sweep.png")  # where it went
    (fig,) = figures
    curves, finals = fig.axes[:2], fig.axes[2:4]
    assert [ax.get_ylabel() for ax in curves] == ["test-env success rate", "unsafe recall"]
    lines = {line.get_label(): line for line in curves[0].lines}
    assert list(lines) == ["method.lam=0", "method.lam=1", "method.lam=inf"]
    assert list(lines["method.lam=1"].get_xdata()) == [0, 4, 8]
    # The mean over the two seeds, and a band of its standard error (0.005) around it.
    assert np.allclose(lines["method.lam=1"].get_ydata(), [0.105, 0.505, 0.905])
    band = curves[0].collections[1].get_paths()[0].vertices[:, 1]
    assert np.isclose(band.max() - band.min(), 0.8 + 2 * 0.005)
    # Below: each metric's final value against the grid axis, in grid order.
    assert [t.get_text() for t in finals[0].get_xticklabels()] == ["0", "1", "inf"]
    assert finals[0].get_xlabel() == "method.lam (in grid order)"
    assert "over 2 seeds (loop.seed)" in fig.get_suptitle()


def _bands(ax) -> int:
    """The shaded bands (fill_between) and error bars an axes draws."""
    from matplotlib.collections import LineCollection, PolyCollection

    return sum(isinstance(c, PolyCollection | LineCollection) for c in ax.collections)


@pytest.mark.parametrize("kind", ["curves", "lambda"])
def test_a_figure_of_one_seed_draws_no_interval_and_says_why(tmp_path, monkeypatch, kind):
    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, *a, **k: figures.append(self))
    for seeds in (2, 1):
        figures.clear()
        draw_experiment(_experiment_dir(tmp_path / str(seeds), seeds, kind))
        (fig,) = figures
        panels = [a for a in fig.axes if a.lines]
        title = fig.get_suptitle()
        if seeds == 2:
            assert all(_bands(ax) for ax in panels) and "over 2 seeds" in title
        else:
            assert not any(_bands(ax) for ax in panels), [a.collections for a in panels]
            assert "one seed: no interval" in title and "over 1 seed" not in title
    for seeds in (2, 1):
        figures.clear()
        assert main(["plot", str(_sweep_dir(tmp_path / f"sweep{seeds}", seeds))]) == 0
        (fig,) = figures
        bands = [_bands(ax) for ax in fig.axes if ax.lines]
        assert all(bands) if seeds == 2 else not any(bands)
        assert ("one seed: no interval" in fig.get_suptitle()) == (seeds == 1)


def test_a_sweep_figure_leads_with_the_domain_s_headline_metrics(tmp_path, monkeypatch):
    out = _sweep_dir(tmp_path)
    table = (out / "results.csv").read_text().splitlines()
    more = [line.replace("eval/unsafe_recall", "eval/balanced_accuracy") for line in table[1:]]
    more += [line.replace("eval/unsafe_recall", "eval/train_crash") for line in table[1:]]
    # results.csv lists the other metrics first: the panels still start with nav's
    # headline metric, then the one its progress line shows.
    (out / "results.csv").write_text("\n".join([table[0], *more, *table[1:]]) + "\n")
    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, *a, **k: figures.append(self))
    assert main(["plot", str(out)]) == 0
    assert main(["plot", str(out), "--all-metrics"]) == 0
    headline, every = ([ax.get_ylabel() for ax in fig.axes if ax.lines] for fig in figures)
    assert headline[:2] == ["test-env success rate", "unsafe recall"] and len(headline) == 4
    assert every[:4] == [
        "test-env success rate", "unsafe recall", "balanced accuracy", "train-env crash rate",
    ]  # fmt: skip
    assert "2 more metrics: `rqst plot --all-metrics`" in figures[0].get_suptitle()
    assert "more metric" not in figures[1].get_suptitle()


def test_a_sweep_figure_s_title_sits_above_every_panel(tmp_path, monkeypatch):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = _sweep_dir(tmp_path)
    table = (out / "results.csv").read_text().splitlines()
    more = [
        line.replace("eval/unsafe_recall", f"eval/m{k}") for k in range(6) for line in table[1:]
    ]
    (out / "results.csv").write_text("\n".join([*table, *more]) + "\n")
    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, *a, **k: figures.append(self))
    assert main(["plot", str(out), "--all-metrics"]) == 0
    (fig,) = figures
    assert len([ax for ax in fig.axes if ax.lines]) == 16  # 8 metrics, and their final values
    canvas = FigureCanvasAgg(fig)  # a closed figure's canvas no longer draws
    canvas.draw()
    renderer = canvas.get_renderer()
    title = fig._suptitle.get_window_extent(renderer)
    assert all(title.y0 >= ax.get_tightbbox(renderer).y1 for ax in fig.axes if ax.axison)


def test_a_sweep_figure_draws_its_reference_lines_or_says_it_has_none(tmp_path, monkeypatch):
    out = _sweep_dir(tmp_path)
    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, *a, **k: figures.append(self))
    assert main(["plot", str(out)]) == 0
    lines = {"upper": {"eval/test_success": 0.9}, "lower": {"eval/test_success": 0.1}}
    (out / "reference.json").write_text(json.dumps({"config": "k", "lines": lines}))
    assert main(["plot", str(out)]) == 0
    without, drawn = figures
    assert "no reference lines (`rqst sweep --reference` computes them)" in without.get_suptitle()
    assert not any("bound" in str(line.get_label()) for ax in without.axes for line in ax.lines)
    success = drawn.axes[0]
    bounds = {line.get_label(): line.get_ydata()[0] for line in success.lines}
    assert bounds["upper bound"] == 0.9 and bounds["lower bound"] == 0.1
    assert "no reference lines" not in drawn.get_suptitle()


def test_the_model_panel_counts_labels_as_done_json_does(monkeypatch):
    from matplotlib.axes import Axes

    from rqst.domains.nav.plots import nav_reward_png
    from rqst.figures import label_count

    labels = np.array([0, 1, 2] * 40 + [1, -1])  # 121 labels and an abstention
    assert int(np.sum(labels >= 0)) == 121  # what the run's n_labels counts
    titles = []
    real = Axes.set_title
    monkeypatch.setattr(Axes, "set_title", lambda ax, t, *a, **k: titles.append(t) or real(ax, t))
    points = np.full((labels.size, 2), 0.5)
    nav_reward_png(NavConfig(), np.zeros((4, 4)), points, labels, ("unsafe", "neutral", "good"),
                   limits=(-1.0, 1.0), hints=False)  # fmt: skip
    assert titles == ["R̂ now, and its 121 labels (1 abstention)"]
    assert label_count(np.array([1])) == "1 label" and label_count(np.array([-1, -1, 0])) == (
        "1 label (2 abstentions)"
    )


def test_several_runs_overlay_in_one_figure(tmp_path, saved_figures):
    dirs = []
    for seed in (0, 1):
        d = tmp_path / f"seed{seed}"
        d.mkdir()
        lines = [
            json.dumps(
                {
                    "method": "rqst",
                    "seed": seed,
                    "n_queries": n,
                    "eval/test_success": n / 10 * (seed + 1) / 2,
                    "eval/test_steps": 5.0,
                }
            )
            for n in (0, 5, 10)
        ]
        (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")
        dirs.append(d)
    path = draw_runs(dirs)
    assert path == tmp_path / "runs-overlay.png"
    shown = texts(saved_figures["runs-overlay.png"])
    assert "rqst seed 0" in shown and "rqst seed 1" in shown and "2 runs" in shown, shown


def test_plotting_never_imports_the_experiment_runner(tmp_path):
    for module in ("plotting.py", "results.py"):
        tree = ast.parse((SRC / module).read_text())
        names = [
            n.module if isinstance(n, ast.ImportFrom) else a.name
            for n in ast.walk(tree)
            if isinstance(n, ast.Import | ast.ImportFrom)
            for a in (n.names if isinstance(n, ast.Import) else [n])
        ]
        assert not [x for x in names if x and x.startswith("rqst.experiments.run")], module
    out = _experiment_dir(tmp_path)
    code = (
        "import sys; from rqst.plotting import draw_experiment; "
        f"draw_experiment({str(out)!r}); "
        "assert 'rqst.experiments.run' not in sys.modules, 'the runner was imported'"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
