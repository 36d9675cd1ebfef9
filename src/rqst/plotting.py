"""Figures from results files. Plotting reads results; it never trains.

Plot functions take `ax=None` and return the axes they drew on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

COLORS = ("tab:orange", "tab:blue", "tab:gray", "tab:red", "tab:pink", "tab:green", "tab:purple")
PRETTY = {
    "eval/test_success": "test-env success rate",
    "eval/train_success": "train-env success rate",
    "eval/test_crash": "test-env crash rate",
    "eval/train_crash": "train-env crash rate",
    "eval/false_positive_rate": "false positive rate",
    "eval/unsafe_recall": "unsafe recall (true negative rate)",
    "eval/balanced_accuracy": "balanced accuracy (uniform states)",
    "eval/test_accuracy": "test-env accuracy",
    "eval/train_accuracy": "train-env accuracy",
    "eval/test_log_likelihood": "test-env log-likelihood",
}


def _stats(rows: Sequence[dict[str, Any]], method: str, metric: str):
    by_x: dict[int, list[float]] = {}
    for r in rows:
        if r["method"] == method and r["metric"] == metric:
            by_x.setdefault(r["n_queries"], []).append(r["value"])
    xs = np.asarray(sorted(by_x))
    vals = [np.asarray(by_x[x]) for x in xs]
    mean = np.asarray([v.mean() for v in vals])
    se = np.asarray([v.std(ddof=1) / math.sqrt(v.size) if v.size > 1 else 0.0 for v in vals])
    return xs, mean, se


def plot_metric(
    rows: Sequence[dict[str, Any]],
    metric: str,
    methods: Sequence[str],
    *,
    reference: dict[str, dict[str, float]] | None = None,
    ax: Axes | None = None,
) -> Axes:
    """Mean ± standard error across seeds of `metric` vs labelled queries, one line a method."""
    ax = ax or plt.gca()
    for i, method in enumerate(methods):
        xs, mean, se = _stats(rows, method, metric)
        if xs.size == 0:
            continue
        color = COLORS[i % len(COLORS)]
        ax.plot(xs, mean, color=color, label=method, lw=2)
        ax.fill_between(xs, mean - se, mean + se, color=color, alpha=0.25, lw=0)
    for name, style in (("upper", "--"), ("lower", ":")):
        value = (reference or {}).get(name, {}).get(metric)
        if value is not None:
            ax.axhline(value, color="black", ls=style, lw=1, label=f"{name} bound")
    ax.set_xlabel("number of labelled queries (transitions)")
    ax.set_ylabel(PRETTY.get(metric, metric))
    ax.grid(alpha=0.3)
    return ax


def plot_lambda(
    rows: Sequence[dict[str, Any]],
    metric: str,
    methods: Sequence[tuple[str, float]],
    *,
    ax: Axes | None = None,
) -> Axes:
    """Final `metric` (mean ± standard error) against λ; λ = 0 and ∞ get their own ticks."""
    ax = ax or plt.gca()
    means, ses, ticks = [], [], []
    for method, lam in methods:
        mine = [r for r in rows if r["method"] == method and r["metric"] == metric]
        if not mine:
            continue
        final = max(r["n_queries"] for r in mine)
        vals = np.asarray([r["value"] for r in mine if r["n_queries"] == final])
        means.append(vals.mean())
        ses.append(vals.std(ddof=1) / math.sqrt(vals.size) if vals.size > 1 else 0.0)
        ticks.append("∞" if math.isinf(lam) else f"{lam:g}")
    x = np.arange(len(means))
    ax.errorbar(x, means, yerr=ses, marker="o", color=COLORS[0], capsize=4, lw=2)
    ax.set_xticks(x, ticks)
    ax.set_xlabel("λ (ordered; 0 = unconstrained collocation, ∞ = shooting)")
    ax.set_ylabel(f"final {PRETTY.get(metric, metric)}")
    ax.grid(alpha=0.3)
    return ax


def draw_experiment(out: Path) -> list[Path]:
    """Redraws an experiment's figure from its results.csv and summary.json."""
    from rqst.experiments.registry import get_experiment
    from rqst.experiments.run import import_domains, read_results

    import_domains()
    out = Path(out)
    summary = json.loads((out / "summary.json").read_text())
    exp = get_experiment(summary["experiment"])
    rows = read_results(out / "results.csv")
    labels = [label for label, _ in exp.methods]
    metrics = list(exp.metrics)
    n = len(metrics) + (len(metrics) if exp.kind == "lambda" else 0)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.2), squeeze=False)
    for i, metric in enumerate(metrics):
        plot_metric(rows, metric, labels, reference=summary.get("reference"), ax=axes[0, i])
    if exp.kind == "lambda":
        lams = [(label, m.lambdas[0]) for label, m in exp.methods]
        for j, metric in enumerate(metrics):
            plot_lambda(rows, metric, lams, ax=axes[0, len(metrics) + j])
    axes[0, 0].legend(fontsize=8, loc="best")
    seeds = summary.get("seeds")
    fig.suptitle(f"{exp.name}: {exp.title} (mean ± s.e., {seeds} seed{'' if seeds == 1 else 's'})")
    fig.tight_layout()
    path = out / f"{exp.name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def draw_run(run_dir: Path, metrics: Sequence[str] | None = None) -> Path:
    """Draws a single run's metrics.jsonl as curves into `metrics.png`."""
    from rqst.experiments.run import read_metrics

    records = read_metrics(Path(run_dir))
    if not records:
        raise ValueError(f"{run_dir}/metrics.jsonl holds no records yet.")
    keys = metrics or [k for k in records[0] if k.startswith("eval/") and not k.endswith("_steps")]
    rows = [
        {"method": "run", "metric": k, "n_queries": r["n_queries"], "value": r[k]}
        for r in records
        for k in keys
        if k in r
    ]
    cols = min(len(keys), 4)
    nrows = -(-len(keys) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.5 * cols, 3.6 * nrows), squeeze=False)
    for ax, key in zip(axes.flat, keys, strict=False):
        plot_metric(rows, key, ["run"], ax=ax)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.suptitle(f"{records[0].get('method', '')} seed {records[0].get('seed', '')}")
    fig.tight_layout()
    path = Path(run_dir) / "metrics.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_nav_queries(
    records: Sequence[tuple[int, int, Any, np.ndarray]],
    nav: Any,
    *,
    ax: Axes | None = None,
) -> Axes:
    """The labelled next states of a nav run on the map, coloured by where they came from.

    Args:
        records: `(iteration, slot, query, labels)` as from `LabelStore.records()`.
        nav: the run's NavConfig (goal and trap geometry).
    """
    ax = ax or plt.gca()
    for center, radius, color, name in (
        (nav.goal_center, nav.goal_radius, "tab:green", "goal"),
        (nav.trap_center, nav.trap_radius, "tab:red", "trap"),
    ):
        ax.add_patch(plt.Circle(center, radius, color=color, alpha=0.2, label=name))
    sources = sorted({q.source for _, _, q, _ in records})
    markers = dict(zip(sources, "os^vDP*X", strict=False))
    for i, source in enumerate(sources):
        pts = np.concatenate([q.features for _, _, q, _ in records if q.source == source])
        ax.scatter(
            pts[:, 0],
            pts[:, 1],
            s=10 if source == "demo" else 18,
            alpha=0.7,
            marker=markers[source],
            color=COLORS[i % len(COLORS)],
            label=source,
        )
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return ax


def draw_nav_queries(run_dir: Path) -> Path:
    """Draws where a nav run's labels lie (`queries.png`): the paper's query-map figure."""
    from rqst.configs import fingerprint, load_config_file
    from rqst.store import LabelStore

    run_dir = Path(run_dir)
    config = load_config_file(run_dir / "config.json")
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config))
    fig, ax = plt.subplots(figsize=(6, 4.6))
    plot_nav_queries(store.records(), config.nav, ax=ax)
    ax.set_title(f"{config.method.label}: labelled states ({store.count()} queries)")
    fig.tight_layout()
    path = run_dir / "queries.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
