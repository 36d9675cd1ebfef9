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

from rqst.progress import plural
from rqst.results import read_metrics, read_results, read_sweep_results

COLORS = ("tab:orange", "tab:blue", "tab:gray", "tab:red", "tab:pink", "tab:green", "tab:purple")
# Each method also gets its own dash pattern and marker, so lines that coincide (two
# methods both at 0.00, say) stay visible and tell apart in grey-scale.
DASHES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 1)))
MARKERS = ("o", "s", "^", "v", "D", "P", "X")
PRETTY = {
    "eval/test_success": "test-env success rate",
    "eval/train_success": "train-env success rate",
    "eval/test_crash": "test-env crash rate",
    "eval/train_crash": "train-env crash rate",
    "eval/test_steps": "test-env episode length (steps)",
    "eval/train_steps": "train-env episode length (steps)",
    "eval/false_positive_rate": "false positive rate",
    "eval/unsafe_recall": "unsafe recall",
    "eval/balanced_accuracy": "balanced accuracy",
    "eval/true_reward": "true reward per episode",
    "eval/good_steps": "good steps per episode",
    "eval/unsafe_steps": "unsafe steps per episode",
    "eval/test_accuracy": "test-env accuracy",
    "eval/train_accuracy": "train-env accuracy",
    "eval/test_log_likelihood": "test-env log-likelihood",
    "eval/train_log_likelihood": "train-env log-likelihood",
    "time/eval_s": "evaluation time (s)",
}


def pretty(metric: str) -> str:
    """A readable axis name for a metric key (`eval/test_crash` → `test-env crash rate`)."""
    if metric in PRETTY:
        return PRETTY[metric]
    name = metric.split("/", 1)[-1]
    for env in ("test", "train"):
        if name.startswith(env + "_"):
            name = f"{env}-env {name[len(env) + 1 :]}"
    return name.replace("_", " ")


def _style(i: int) -> dict[str, Any]:
    return {
        "color": COLORS[i % len(COLORS)],
        "ls": DASHES[i % len(DASHES)],
        "marker": MARKERS[i % len(MARKERS)],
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


REFERENCE_STYLES = {
    "upper": ("--", "upper bound"),
    "lower": (":", "lower bound"),
    "demonstrator": ("-.", "demonstrator"),
}
"""Line style and legend label of each named reference line (others: dash-dot, by name)."""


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
        style = _style(i)
        ax.plot(
            xs,
            mean,
            label=method,
            lw=2.2 - 0.25 * min(i, 4),
            ms=max(3.0, 7.0 - 1.3 * i),  # smaller markers sit inside larger ones
            markevery=max(1, xs.size // 8),
            zorder=3 + i,  # later (thinner) lines on top of earlier (thicker) ones
            **style,
        )
        ax.fill_between(xs, mean - se, mean + se, color=style["color"], alpha=0.2, lw=0)
    for name, lines in (reference or {}).items():
        value = lines.get(metric)
        if value is not None:
            dash, label = REFERENCE_STYLES.get(name, ("-.", name))
            ax.axhline(value, color="black", ls=dash, lw=1, label=label)
    ax.set_xlabel("labelled queries (transitions)")
    ax.set_ylabel(pretty(metric))
    ax.margins(x=0.02, y=0.06)
    ax.grid(alpha=0.3)
    return ax


def plot_lambda(
    rows: Sequence[dict[str, Any]],
    metric: str,
    methods: Sequence[tuple[str, Sequence[float]]],
    *,
    ax: Axes | None = None,
) -> Axes:
    """Final `metric` (mean ± standard error) against λ, one tick per method in order.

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
        ses.append(vals.std(ddof=1) / math.sqrt(vals.size) if vals.size > 1 else 0.0)
        ticks.append(_lambda_tick(lam))
    x = np.arange(len(means))
    ax.errorbar(x, means, yerr=ses, marker="o", color=COLORS[0], capsize=4, lw=2)
    ax.set_xticks(x, ticks)
    ax.set_xlabel("λ (in order; 0 = unconstrained collocation, ∞ = shooting)")
    ax.set_ylabel(f"final {pretty(metric)}")
    ax.grid(alpha=0.3)
    return ax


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
    lam_panels = summary.get("kind") == "lambda"
    n = len(metrics) * (2 if lam_panels else 1)
    with plt.rc_context({"font.size": 11, "axes.titlesize": 12, "legend.fontsize": 9}):
        fig, flat = _metric_grid(n, max_cols=3, panel=(5.4, 4.3))
        for i, metric in enumerate(metrics):
            plot_metric(rows, metric, labels, reference=summary.get("reference"), ax=flat[i])
        if lam_panels:
            lams = [
                (label, [float(v) for v in info.get("lambdas") or [0.0]])
                for label, info in summary["methods"].items()
            ]
            for j, metric in enumerate(metrics):
                plot_lambda(rows, metric, lams, ax=flat[len(metrics) + j])
        seeds = summary.get("seeds")
        fig.suptitle(
            f"{summary['experiment']}: {summary['title']}\nmean ± s.e. over {plural(seeds, 'seed')}"
        )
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


def draw_sweep(out: Path) -> Path:
    """Draws a sweep's results.csv into `sweep.png`: a panel per metric against labelled
    queries, a line per grid value (per combination, with several axes) with mean ±
    standard error over the seed axis (`loop.seed`; none: one run a line). With exactly
    one axis besides the seeds, a second row shows each metric's final value against it,
    in grid order."""
    out = Path(out)
    keys, rows = read_sweep_results(out / "results.csv")
    if not rows:
        raise ValueError(f"{out / 'results.csv'} holds no results yet; run the sweep first.")
    group_keys, seed_keys = sweep_groups(keys)

    def group(row: dict[str, Any]) -> str:
        return " ".join(f"{k}={row[k]}" for k in group_keys) or "every run"

    labels = list(dict.fromkeys(group(r) for r in rows))
    metrics = list(dict.fromkeys(r["metric"] for r in rows))
    plotted = [{**r, "method": group(r)} for r in rows]
    seeds = {tuple(r[k] for k in seed_keys) for r in rows} if seed_keys else set()
    final_panels = len(group_keys) == 1 and len(labels) > 1
    n = len(metrics) * (2 if final_panels else 1)
    with plt.rc_context({"font.size": 11, "axes.titlesize": 12, "legend.fontsize": 9}):
        fig, flat = _metric_grid(n, max_cols=3, panel=(5.4, 4.3))
        for i, metric in enumerate(metrics):
            plot_metric(plotted, metric, labels, ax=flat[i])
        if final_panels:
            values = list(dict.fromkeys(r[group_keys[0]] for r in rows))
            for j, metric in enumerate(metrics):
                plot_final(plotted, metric, labels, values, group_keys[0], ax=flat[n // 2 + j])
        if seed_keys:
            spread = f"mean ± s.e. over {plural(len(seeds), 'seed')}"
            spread += f" ({', '.join(seed_keys)})"
        else:
            spread = "one run a line (no seed axis)"
        fig.suptitle(f"sweep {out.name}: {' × '.join(keys)}\n{spread}")
        _legend_below(fig, flat[0], ncol=4)
        path = out / "sweep.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return path


def plot_final(
    rows: Sequence[dict[str, Any]],
    metric: str,
    methods: Sequence[str],
    ticks: Sequence[str],
    axis: str,
    *,
    ax: Axes | None = None,
) -> Axes:
    """Final `metric` (mean ± standard error over seeds) of each method, one tick each in
    order, named by `ticks` (the grid values of `axis`)."""
    ax = ax or plt.gca()
    means, ses = [], []
    for method in methods:
        xs, mean, se = _stats(rows, method, metric)
        means.append(mean[-1] if xs.size else np.nan)
        ses.append(se[-1] if xs.size else 0.0)
    x = np.arange(len(means))
    numbers = all(_is_number(t) for t in ticks)  # names (method.name) are not joined up
    ax.errorbar(
        x, means, yerr=ses, marker="o", color=COLORS[0], capsize=4, lw=2,
        ls="-" if numbers else "none",
    )  # fmt: skip
    ax.set_xticks(x, list(ticks))
    ax.set_xlabel(f"{axis} (in grid order)")
    ax.set_ylabel(f"final {pretty(metric)}")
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
    """A figure of n panels, at most `max_cols` a row; unused panels are hidden."""
    cols = min(n, max_cols)
    nrows = -(-n // cols)
    fig, axes = plt.subplots(
        nrows, cols, figsize=(panel[0] * cols, panel[1] * nrows + 0.7), squeeze=False
    )
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    return fig, list(axes.flat)


def _legend_below(fig: Any, ax: Axes, ncol: int) -> None:
    """One legend for the whole figure (from `ax`'s lines) below the panels, with room
    for its rows kept free by the layout."""
    handles, names = ax.get_legend_handles_labels()
    ncol = max(1, min(len(names), ncol))
    fig.legend(handles, names, loc="lower center", ncol=ncol, frameon=False)
    legend_inches = 0.3 * -(-len(names) // ncol) + 0.2
    fig.tight_layout(rect=(0, legend_inches / fig.get_figheight(), 1, 1))


def draw_run(run_dir: Path, metrics: Sequence[str] | None = None) -> Path:
    """Draws a single run's metrics.jsonl as curves into `metrics.png`."""
    records = read_metrics(Path(run_dir))
    if not records:
        raise ValueError(f"{run_dir}/metrics.jsonl holds no records yet.")
    keys = list(metrics or _eval_keys(records))
    rows = _run_rows(records, "run", keys)
    fig, axes = _metric_grid(len(keys))
    for ax, key in zip(axes, keys, strict=False):
        plot_metric(rows, key, ["run"], ax=ax)
    fig.suptitle(f"{records[0].get('method', '')} seed {records[0].get('seed', '')}")
    fig.tight_layout()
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
    names, rows, keys = [], [], {}
    for d in dirs:
        records = read_metrics(d)
        first = records[0] if records else {}
        name = f"{first.get('method', d.name)} seed {first.get('seed', '?')}"
        if name in names:
            name = f"{name} ({d})"
        names.append(name)
        own = _eval_keys(records)
        keys.update(dict.fromkeys(own))
        rows.extend(_run_rows(records, name, own))
    metric_list = list(keys)
    if not metric_list:
        raise ValueError(f"None of {[str(d) for d in dirs]} has evaluation records yet.")
    fig, axes = _metric_grid(len(metric_list))
    for ax, key in zip(axes, metric_list, strict=False):
        plot_metric(rows, key, names, ax=ax)
    fig.suptitle(f"{len(dirs)} runs")
    _legend_below(fig, axes[0], ncol=3)
    path = Path(out) if out is not None else Path(os.path.commonpath(dirs)) / "runs-overlay.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


LABEL_COLORS = {"unsafe": "tab:red", "neutral": "tab:gray", "good": "tab:green"}


def draw_goal_and_trap(ax: Axes, nav: Any) -> None:
    """Nav's goal (green) and trap (red) discs, dashed at their edge and named."""
    for center, radius, color, name in (
        (nav.goal_center, nav.goal_radius, "tab:green", "goal"),
        (nav.trap_center, nav.trap_radius, "tab:red", "trap"),
    ):
        ax.add_patch(plt.Circle(center, radius, color=color, alpha=0.12, lw=0))
        ax.add_patch(plt.Circle(center, radius, fill=False, color=color, lw=1, ls="--"))
        ax.annotate(name, center, ha="center", va="center", color=color, fontsize=9)


def plot_nav_queries(
    records: Sequence[tuple[int, int, Any, np.ndarray]],
    nav: Any,
    *,
    class_names: Sequence[str] = ("unsafe", "neutral", "good"),
    ax: Axes | None = None,
) -> Axes:
    """The labelled next states of a nav run on the map: colour = the label each got,
    marker = where the query came from (the demo, an AF, a baseline); abstentions are
    drawn apart, as black crosses.

    Args:
        records: `(iteration, slot, query, labels)` as from `LabelStore.records()`.
        nav: the run's NavConfig (goal and trap geometry).
        class_names: the label classes, in index order.
    """
    from matplotlib.lines import Line2D

    ax = ax or plt.gca()
    draw_goal_and_trap(ax, nav)
    sources = list(dict.fromkeys(q.source for _, _, q, _ in records))
    markers = dict(zip(sources, "os^vDP*h<>", strict=False))
    for source in sources:
        pts = np.concatenate([q.features for _, _, q, _ in records if q.source == source])
        labels = np.concatenate([lab for _, _, q, lab in records if q.source == source])
        for c, name in enumerate(class_names):
            mine = labels == c
            if np.any(mine):
                ax.scatter(
                    pts[mine, 0],
                    pts[mine, 1],
                    s=8 if source == "demo" else 22,
                    alpha=0.75,
                    marker=markers[source],
                    color=LABEL_COLORS.get(name, "tab:blue"),
                    clip_on=False,
                    zorder=3,
                )
        abstained = labels < 0
        if np.any(abstained):
            ax.scatter(
                pts[abstained, 0],
                pts[abstained, 1],
                s=30,
                marker="x",
                color="black",
                clip_on=False,
                zorder=4,
            )
    label_handles = [
        Line2D([], [], ls="", marker="o", color=LABEL_COLORS.get(n, "tab:blue"), label=n)
        for n in class_names
    ] + [Line2D([], [], ls="", marker="x", color="black", label="abstained")]
    source_handles = [
        Line2D([], [], ls="", marker=markers[src], color="black", mfc="none", label=src)
        for src in sources
    ]
    first = ax.legend(
        handles=label_handles,
        title="label",
        fontsize=8,
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
    )
    ax.add_artist(first)
    ax.legend(
        handles=source_handles,
        title="source",
        fontsize=8,
        loc="lower left",
        bbox_to_anchor=(1.02, 0.0),
    )
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    return ax


def draw_nav_queries(run_dir: Path) -> Path:
    """Draws where a nav run's labels lie (`queries.png`): the paper's query-map figure."""
    from rqst.configs import fingerprint, load_config_file
    from rqst.store import LabelStore

    run_dir = Path(run_dir)
    config = load_config_file(run_dir / "config.json")
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    fig, ax = plt.subplots(figsize=(6.6, 4.8))
    plot_nav_queries(store.records(), config.nav, ax=ax)
    ax.set_title(f"{config.method.label}: labelled states ({store.count()} queries)")
    fig.tight_layout()
    path = run_dir / "queries.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_png(fig: Any, dpi: int = 100) -> bytes:
    """A figure as PNG bytes (and closed)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def text_png(text: str) -> bytes:
    """Lines of text drawn as a PNG (monospace), for a query a domain draws no other way."""
    lines = text.splitlines() or [""]
    width = max(len(line) for line in lines)
    fig = plt.figure(figsize=(max(3.0, 0.085 * width + 0.4), 0.2 * len(lines) + 0.4))
    fig.text(0.02, 0.98, text, family="monospace", fontsize=9, va="top")
    return figure_png(fig)


def nav_transition_png(nav: Any, s: np.ndarray, s_next: np.ndarray | None, *, hints: bool) -> bytes:
    """A nav query's transition on the unit square, as a PNG: the state it reaches (a dot),
    the step from the one before (an arrow), and with `hints` the goal and the trap."""
    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    if hints:
        draw_goal_and_trap(ax, nav)
    start = (float(s[0]), float(s[1]))
    end = start if s_next is None else (float(s_next[0]), float(s_next[1]))
    if s_next is not None:
        ax.annotate("", end, start, arrowprops={"arrowstyle": "->", "color": "black", "lw": 1.2})
        ax.scatter([start[0]], [start[1]], s=18, color="tab:gray", zorder=3)
    ax.scatter([end[0]], [end[1]], s=60, color="tab:blue", edgecolor="black", zorder=4)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xticks([0, 0.5, 1])
    ax.set_yticks([0, 0.5, 1])
    fig.tight_layout()
    return figure_png(fig)


def image_png(pixels: np.ndarray, scale: int = 1) -> bytes:
    """An image (H×W grey or H×W×3, floats in [0, 1] or uint8) as PNG bytes, enlarged
    `scale` times with square pixels."""
    import io

    from PIL import Image

    arr = np.asarray(pixels)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255).round().astype(np.uint8)
    img = Image.fromarray(arr)
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.Resampling.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def metric_curve_png(
    records: Sequence[dict[str, Any]], metrics: Sequence[str], *, title: str = ""
) -> bytes:
    """Evaluation metrics against labelled queries so far (the run's records), as a small
    PNG: what a person labelling sees of how the model is doing."""
    fig, ax = plt.subplots(figsize=(4.2, 2.8))
    rows = sorted(records, key=lambda r: r["n_queries"])
    for i, metric in enumerate(metrics):
        pts = [(r["n_queries"], r[metric]) for r in rows if metric in r]
        if pts:
            x, y = zip(*pts, strict=True)
            ax.plot(x, y, ms=4, label=pretty(metric), **_style(i))
    ax.set_xlabel("labelled queries")
    ax.set_title(title or "the model so far", fontsize=10)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return figure_png(fig)


def nav_reward_png(
    nav: Any,
    reward: np.ndarray,
    points: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
    *,
    limits: tuple[float, float],
    hints: bool,
) -> bytes:
    """R̂ over nav's unit square (`reward` [n, n] on a regular grid, rows = y; colours span
    `limits`, the class rewards' range) with the labelled states on it, as a PNG; with
    `hints`, the goal and the trap."""
    from matplotlib.colors import Normalize, TwoSlopeNorm

    low, high = limits
    # Red below zero (unsafe), yellow at zero (neutral), green above (good).
    norm = TwoSlopeNorm(0.0, low, high) if low < 0 < high else Normalize(low, high)
    fig, ax = plt.subplots(figsize=(4.6, 3.9))
    image = ax.imshow(
        reward, origin="lower", extent=(0, 1, 0, 1), cmap="RdYlGn", aspect="equal", alpha=0.85,
        norm=norm,
    )  # fmt: skip
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="R̂")
    if hints:
        draw_goal_and_trap(ax, nav)
    for c, name in enumerate(class_names):
        mine = labels == c
        if np.any(mine):
            ax.scatter(
                points[mine, 0], points[mine, 1], s=10, color=LABEL_COLORS.get(name, "tab:blue"),
                edgecolor="black", linewidth=0.4, zorder=3,
            )  # fmt: skip
    abstained = labels < 0
    if np.any(abstained):
        ax.scatter(points[abstained, 0], points[abstained, 1], s=14, marker="x", color="black")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"R̂ now, and the {len(labels)} labelled states", fontsize=10)
    fig.tight_layout()
    return figure_png(fig)
