"""Figures from results files. Plotting reads results; it never trains.

Plot functions take `ax=None` and return the axes they drew on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

from rqst.errors import ConfigError

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from rqst.figures import COLORS, pretty, style
from rqst.progress import plural
from rqst.registry import DomainRegistryError, get_domain
from rqst.results import (
    INTERVAL_NAMES,
    NO_INTERVAL,
    mean_ci,
    mean_stderr,
    read_metrics,
    read_results,
    read_sweep_results,
)


def metric_names(domain: str | None) -> Mapping[str, str]:
    """The named domain's readable metric names (none for a domain that does not load:
    its figures still draw, with names made from the keys)."""
    if not domain:
        return {}
    try:
        return get_domain(domain).metric_names
    except DomainRegistryError:
        return {}


def _run_domain(run_dir: Path) -> str | None:
    try:
        return json.loads((Path(run_dir) / "config.json").read_text()).get("domain")
    except (OSError, ValueError, AttributeError):
        return None


def _stats(rows: Sequence[dict[str, Any]], method: str, metric: str, band: str = "stderr"):
    """xs, means, the band's lower and upper edges (mean ± s.e., or the mean's 95%
    t-interval over seeds) and the number of seeds at each x (a band needs two)."""
    by_x: dict[int, list[float]] = {}
    for r in rows:
        if r["method"] == method and r["metric"] == metric:
            by_x.setdefault(r["n_queries"], []).append(r["value"])
    xs = np.asarray(sorted(by_x))
    vals = [np.asarray(by_x[x]) for x in xs]
    mean = np.asarray([v.mean() for v in vals])
    counts = np.asarray([v.size for v in vals], int)
    if band == "t":
        cis = np.asarray([mean_ci(v.tolist())[1:] for v in vals]).reshape(-1, 2)
        return xs, mean, cis[:, 0], cis[:, 1], counts
    se = np.asarray([mean_stderr(v.tolist())[1] for v in vals])
    return xs, mean, mean - se, mean + se, counts


REFERENCE_STYLES = {
    "upper": ("--", "upper bound"),
    "lower": (":", "lower bound"),
    "demonstrator": ("-.", "demonstrator"),
    "prior": ((0, (1, 1)), "behaviour prior alone"),
}
"""Line style and legend label of each named reference line (others: dash-dot, by name)."""


X_LABELS = "labelled queries (transitions)"
"""The x-axis of a learning curve whose runs answer by labels alone."""


def plot_metric(
    rows: Sequence[dict[str, Any]],
    metric: str,
    methods: Sequence[str],
    *,
    reference: dict[str, dict[str, float]] | None = None,
    names: Mapping[str, str] | None = None,
    ax: Axes | None = None,
    band: str = "stderr",
    xlabel: str = X_LABELS,
) -> Axes:
    """Mean across seeds of `metric` vs labelled queries, one line a method, in a band of
    ± standard error (`band="stderr"`) or the mean's 95% t-interval (`"t"`); no band
    where a method has fewer than two seeds. (`xlabel`: the x-axis' title, for what the
    runs counted.)"""
    ax = ax or plt.gca()
    for i, method in enumerate(methods):
        xs, mean, lo, hi, counts = _stats(rows, method, metric, band)
        if xs.size == 0:
            continue
        line = style(i)
        ax.plot(
            xs,
            mean,
            label=method,
            lw=2.2 - 0.25 * min(i, 4),
            ms=max(3.0, 7.0 - 1.3 * i),  # smaller markers sit inside larger ones
            markevery=max(1, xs.size // 8),
            zorder=3 + i,  # later (thinner) lines on top of earlier (thicker) ones
            **line,
        )
        if np.any(counts > 1):
            spread = counts > 1
            ax.fill_between(xs, lo, hi, where=spread, color=line["color"], alpha=0.2, lw=0)
    for name, lines in (reference or {}).items():
        value = lines.get(metric)
        if value is not None:
            dash, label = REFERENCE_STYLES.get(name, ("-.", name))
            ax.axhline(value, color="black", ls=dash, lw=1, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(pretty(metric, names))
    ax.margins(x=0.02, y=0.06)
    ax.grid(alpha=0.3)
    return ax


def plot_lambda(
    rows: Sequence[dict[str, Any]],
    metric: str,
    methods: Sequence[tuple[str, Sequence[float]]],
    *,
    names: Mapping[str, str] | None = None,
    ax: Axes | None = None,
) -> Axes:
    """Final `metric` (mean ± standard error; no error bar over fewer than two seeds)
    against λ, one tick per method in order.

    Args:
        methods: (legend label, λ per AF); a tick shows one λ, or the tuple when they differ.
    """
    ax = ax or plt.gca()
    means, ses, ticks = [], [], []
    for method, lam in methods:
        mine = [r for r in rows if r["method"] == method and r["metric"] == metric]
        if not mine:
            continue
        final = max(r["n_queries"] for r in mine)
        vals = np.asarray([r["value"] for r in mine if r["n_queries"] == final])
        means.append(vals.mean())
        ses.append(vals.std(ddof=1) / math.sqrt(vals.size) if vals.size > 1 else np.nan)
        ticks.append(_lambda_tick(lam))
    x = np.arange(len(means))
    ax.errorbar(x, means, yerr=_bars(ses), marker="o", color=COLORS[0], capsize=4, lw=2)
    ax.set_xticks(x, ticks)
    ax.set_xlabel("λ (in order; 0 = unconstrained collocation, ∞ = shooting)")
    ax.set_ylabel(f"final {pretty(metric, names)}")
    ax.grid(alpha=0.3)
    return ax


def _bars(ses: Sequence[float]) -> np.ndarray | None:
    """Error bars of these standard errors (NaN: one seed, no bar); None when none has one."""
    arr = np.asarray(ses, float)
    return None if np.all(np.isnan(arr)) else np.nan_to_num(arr, nan=0.0)


def _lambda_tick(lams: Sequence[float]) -> str:
    def fmt(v: float) -> str:
        return "∞" if math.isinf(v) else f"{v:g}"

    values = [float(v) for v in lams]
    if len(set(values)) == 1:
        return fmt(values[0])
    return "(" + ", ".join(fmt(v) for v in values) + ")"


def draw_experiment(out: Path) -> list[Path]:
    """Redraws an experiment's figure from its results.csv and summary.json alone."""
    out = Path(out)
    summary = json.loads((out / "summary.json").read_text())
    rows = read_results(out / "results.csv")
    labels = list(summary["methods"])
    metrics = list(summary["plotted_metrics"])
    names = metric_names(summary.get("domain"))
    lam_panels = summary.get("kind") == "lambda"
    band = summary.get("interval", "stderr")
    n = len(metrics) * (2 if lam_panels else 1)
    # A comparison is one answer, as a transition's label is (MethodConfig.label: "+pairs").
    compares = any("+pairs" in str(info.get("config", "")) for info in summary["methods"].values())
    xlabel = "answers (transitions labelled or pairs compared)" if compares else X_LABELS
    with plt.rc_context({"font.size": 11, "axes.titlesize": 12, "legend.fontsize": 9}):
        fig, flat = _metric_grid(n, max_cols=3, panel=(5.4, 4.3))
        for i, metric in enumerate(metrics):
            plot_metric(
                rows, metric, labels, reference=summary.get("reference"), names=names,
                ax=flat[i], band=band, xlabel=xlabel,
            )  # fmt: skip
        if lam_panels:
            lams = [
                (label, [float(v) for v in info.get("lambdas") or [0.0]])
                for label, info in summary["methods"].items()
            ]
            for j, metric in enumerate(metrics):
                plot_lambda(rows, metric, lams, names=names, ax=flat[len(metrics) + j])
        seeds = summary.get("seeds")
        spread = f", {INTERVAL_NAMES['t']}" if band == "t" else " ± s.e."
        over = f"mean{spread} over {plural(seeds, 'seed')}"
        if seeds is not None and seeds < 2:
            over = f"mean of {NO_INTERVAL}"
        labeller = f"; labeller: {summary['labeller']}" if summary.get("labeller") else ""
        fig.suptitle(f"{summary['experiment']}: {summary['title']}\n{over}{labeller}")
        _legend_below(fig, flat[0], ncol=4)
        path = out / f"{summary['experiment']}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return [path]


def sweep_groups(keys: Sequence[str]) -> tuple[list[str], list[str]]:
    """A sweep's grid keys split into those a figure groups by (a line each combination of
    their values) and its seed keys (`loop.seed`: averaged over)."""
    seeds = [k for k in keys if k.replace("-", "_").split(".")[-1] == "seed"]
    return [k for k in keys if k not in seeds], seeds


def headline_metrics(domain: str | None) -> tuple[str, ...]:
    """The named domain's headline metrics: its `headline_metric`, then its
    `progress_metrics` (none for a domain that does not load)."""
    if not domain:
        return ()
    try:
        cls = get_domain(domain).domain_class
    except DomainRegistryError:
        return ()
    return (cls.headline_metric, *cls.progress_metrics)


def draw_sweep(out: Path, *, all_metrics: bool = False) -> Path:
    """Draws a sweep's results.csv into `sweep.png`: a panel per metric against labelled
    queries, a line per grid value (per combination, with several axes) with mean ±
    standard error over the seed axis (`loop.seed`; none: one run a line; one seed: no
    band). With exactly one axis besides the seeds, a second row shows each metric's
    final value against it, in grid order.

    The panels are the domain's headline metrics (`headline_metrics`), the rest only
    with `all_metrics` (after them); every metric where the domain names none or the
    results hold none of them. The reference lines are drawn from `reference.json`
    (`rqst sweep --reference`); without it, the title says there are none.
    """
    out = Path(out)
    keys, rows = read_sweep_results(out / "results.csv")
    if not rows:
        raise ConfigError(f"{out / 'results.csv'} holds no results yet; run the sweep first.")
    group_keys, seed_keys = sweep_groups(keys)
    domains = (_run_domain(d) for d in sorted(out.glob("runs/*")))
    domain = next((d for d in domains if d), None)
    names = metric_names(domain)

    def group(row: dict[str, Any]) -> str:
        return " ".join(f"{k}={row[k]}" for k in group_keys) or "every run"

    labels = list(dict.fromkeys(group(r) for r in rows))
    found = list(dict.fromkeys(r["metric"] for r in rows))
    first = [m for m in headline_metrics(domain) if m in found]
    rest = [m for m in found if m not in first]
    metrics = [*first, *rest] if all_metrics or not first else first
    hidden = len(found) - len(metrics)
    reference = _sweep_reference(out)
    plotted = [{**r, "method": group(r)} for r in rows]
    seeds = {tuple(r[k] for k in seed_keys) for r in rows} if seed_keys else set()
    final_panels = len(group_keys) == 1 and len(labels) > 1
    n = len(metrics) * (2 if final_panels else 1)
    with plt.rc_context({"font.size": 11, "axes.titlesize": 12, "legend.fontsize": 9}):
        fig, flat = _metric_grid(n, max_cols=3, panel=(5.4, 4.3))
        for i, metric in enumerate(metrics):
            plot_metric(plotted, metric, labels, reference=reference, names=names, ax=flat[i])
        if final_panels:
            values = list(dict.fromkeys(r[group_keys[0]] for r in rows))
            for j, metric in enumerate(metrics):
                plot_final(
                    plotted, metric, labels, values, group_keys[0], names=names, ax=flat[n // 2 + j]
                )
        if seed_keys and len(seeds) > 1:
            spread = f"mean ± s.e. over {plural(len(seeds), 'seed')}"
            spread += f" ({', '.join(seed_keys)})"
        elif seed_keys:
            spread = f"{NO_INTERVAL} ({', '.join(seed_keys)})"
        else:
            spread = "one run a line (no seed axis)"
        notes = [spread]
        if reference is None:
            notes.append("no reference lines (`rqst sweep --reference` computes them)")
        if hidden:
            notes.append(f"{plural(hidden, 'more metric')}: `rqst plot --all-metrics`")
        fig.suptitle(f"sweep {out.name}: {' × '.join(keys)}\n{'; '.join(notes)}")
        _legend_below(fig, flat[0], ncol=4)
        path = out / "sweep.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return path


def _sweep_reference(out: Path) -> dict[str, dict[str, float]] | None:
    """A sweep's reference lines (`rqst sweep --reference` wrote them), or None."""
    try:
        lines = json.loads((out / "reference.json").read_text()).get("lines")
    except (OSError, ValueError, AttributeError):
        return None
    return lines if isinstance(lines, dict) else None


def plot_final(
    rows: Sequence[dict[str, Any]],
    metric: str,
    methods: Sequence[str],
    ticks: Sequence[str],
    axis: str,
    *,
    names: Mapping[str, str] | None = None,
    ax: Axes | None = None,
) -> Axes:
    """Final `metric` (mean ± standard error over seeds; no error bar over fewer than
    two) of each method, one tick each in order, named by `ticks` (the grid values of
    `axis`)."""
    ax = ax or plt.gca()
    means, ses = [], []
    for method in methods:
        xs, mean, _lo, hi, counts = _stats(rows, method, metric)
        means.append(mean[-1] if xs.size else np.nan)
        ses.append(hi[-1] - mean[-1] if xs.size and counts[-1] > 1 else np.nan)
    x = np.arange(len(means))
    numbers = all(_is_number(t) for t in ticks)  # names (method.name) are not joined up
    ax.errorbar(
        x, means, yerr=_bars(ses), marker="o", color=COLORS[0], capsize=4, lw=2,
        ls="-" if numbers else "none",
    )  # fmt: skip
    ax.set_xticks(x, list(ticks))
    ax.set_xlabel(f"{axis} (in grid order)")
    ax.set_ylabel(f"final {pretty(metric, names)}")
    ax.grid(alpha=0.3)
    return ax


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _run_rows(records: Sequence[dict[str, Any]], name: str, keys: Sequence[str]):
    return [
        {"method": name, "metric": k, "n_queries": r["n_queries"], "value": r[k]}
        for r in records
        for k in keys
        if k in r
    ]


def _eval_keys(records: Sequence[dict[str, Any]]) -> list[str]:
    keys: dict[str, None] = {}
    for r in records:
        for k in r:
            if k.startswith("eval/") and not k.endswith("_steps"):
                keys.setdefault(k)
    return list(keys)


def _metric_grid(n: int, max_cols: int = 4, panel: tuple[float, float] = (4.6, 3.7)):
    """A figure of n panels, at most `max_cols` a row; unused panels are hidden. Its
    layout (constrained) keeps room for a suptitle above the panels and a legend below."""
    cols = min(n, max_cols)
    nrows = -(-n // cols)
    fig, axes = plt.subplots(
        nrows, cols, figsize=(panel[0] * cols, panel[1] * nrows + 0.7), squeeze=False,
        layout="constrained",
    )  # fmt: skip
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    return fig, list(axes.flat)


def _legend_below(fig: Any, ax: Axes, ncol: int) -> None:
    """One legend for the whole figure (from `ax`'s lines) below the panels, outside
    them (the constrained layout keeps its rows free)."""
    handles, names = ax.get_legend_handles_labels()
    ncol = max(1, min(len(names), ncol))
    fig.legend(handles, names, loc="outside lower center", ncol=ncol, frameon=False)


def draw_run(run_dir: Path, metrics: Sequence[str] | None = None) -> Path:
    """Draws a single run's metrics.jsonl as curves into `metrics.png`."""
    records = read_metrics(Path(run_dir))
    if not records:
        raise ConfigError(f"{run_dir}/metrics.jsonl holds no records yet.")
    keys = list(metrics or _eval_keys(records))
    rows = _run_rows(records, "run", keys)
    names = metric_names(_run_domain(run_dir))
    fig, axes = _metric_grid(len(keys))
    for ax, key in zip(axes, keys, strict=False):
        plot_metric(rows, key, ["run"], names=names, ax=ax)
    fig.suptitle(f"{records[0].get('method', '')} seed {records[0].get('seed', '')}")
    path = Path(run_dir) / "metrics.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def draw_runs(run_dirs: Sequence[Path], out: Path | None = None) -> Path:
    """Overlays several runs' metrics in one figure, one line per run.

    Args:
        run_dirs: run directories (any domains; a metric missing from a run is skipped).
        out: the PNG (default: `runs-overlay.png` in the runs' common parent directory).
    """
    import os

    dirs = [Path(d) for d in run_dirs]
    labels, rows, keys = [], [], {}
    for d in dirs:
        records = read_metrics(d)
        first = records[0] if records else {}
        name = f"{first.get('method', d.name)} seed {first.get('seed', '?')}"
        if name in labels:
            name = f"{name} ({d})"
        labels.append(name)
        own = _eval_keys(records)
        keys.update(dict.fromkeys(own))
        rows.extend(_run_rows(records, name, own))
    metric_list = list(keys)
    pretty_names: dict[str, str] = {}
    for d in dirs:
        pretty_names.update(metric_names(_run_domain(d)))
    if not metric_list:
        raise ConfigError(f"None of {[str(d) for d in dirs]} has evaluation records yet.")
    fig, axes = _metric_grid(len(metric_list))
    for ax, key in zip(axes, metric_list, strict=False):
        plot_metric(rows, key, labels, names=pretty_names, ax=ax)
    fig.suptitle(f"{len(dirs)} runs")
    _legend_below(fig, axes[0], ncol=3)
    path = Path(out) if out is not None else Path(os.path.commonpath(dirs)) / "runs-overlay.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
