"""The tables the command line prints of an experiment's results: its summary (final
mean ± s.e. per method), its curves (mean and interval at every evaluated label count)
and the demo's table."""

from __future__ import annotations

from pathlib import Path

from rqst.results import INTERVAL_NAMES, NO_INTERVAL


def _seeds(point: dict, summary: dict) -> int:
    """The seeds behind one mean (summaries written before they said: the experiment's)."""
    return int(point.get("n_seeds", summary.get("seeds") or 2))


def _one_seed(summary: dict) -> bool:
    """Whether the summary's every mean is of one seed (its tables then show no interval)."""
    counts = [
        _seeds(stat, summary)
        for info in summary["methods"].values()
        for stat in info["metrics"].values()
    ]
    return bool(counts) and max(counts) < 2


def print_summary(summary: dict) -> None:
    """Prints the final mean ± s.e. of each plotted metric per method (the mean alone
    over fewer than two seeds)."""
    metrics = summary["plotted_metrics"]
    note = f" ({NO_INTERVAL})" if _one_seed(summary) else ""
    print(f"\n{summary['experiment']}: {summary['title']}{note}")
    header = ["method", "n"] + [m.removeprefix("eval/") for m in metrics]
    print(" | ".join(header))
    for label, info in summary["methods"].items():
        cells = [label, str(info["n_queries"])]
        for m in metrics:
            stat = info["metrics"].get(m)
            if stat is None:
                cells.append("-")
            elif _seeds(stat, summary) < 2:
                cells.append(f"{stat['mean']:.3f}")
            else:
                cells.append(f"{stat['mean']:.3f} ± {stat['stderr']:.3f}")
        print(" | ".join(cells))
    if summary.get("interval") in INTERVAL_NAMES:
        print_curves(summary)
    for p in summary.get("figures", []):
        print(f"figure: {p}")
    if summary.get("wall_time_s") is not None:
        print(wall_time(summary))


def print_curves(summary: dict) -> None:
    """Each plotted metric's mean [95% CI] per method at every evaluated label count (the
    mean alone over fewer than two seeds), and each method's median loop time per run."""
    if summary.get("labeller"):
        print(f"labeller: {summary['labeller']}")
    for metric in summary["plotted_metrics"]:
        counts = sorted(
            {p["n"] for info in summary["methods"].values() for p in info["curves"].get(metric, [])}
        )
        name = INTERVAL_NAMES[summary["interval"]]
        points = [p for info in summary["methods"].values() for p in info["curves"].get(metric, [])]
        single = bool(points) and max(_seeds(p, summary) for p in points) < 2
        spread = f"({NO_INTERVAL})" if single else f"[{name} over seeds]"
        print(f"\n{metric.removeprefix('eval/')}: mean {spread}")
        print(" | ".join(["method", *(str(n) for n in counts)]))
        for label, info in summary["methods"].items():
            at = {p["n"]: p for p in info["curves"].get(metric, [])}
            cells = [
                "-"
                if n not in at
                else f"{at[n]['mean']:.3f}"
                if _seeds(at[n], summary) < 2
                else f"{at[n]['mean']:.3f} [{at[n]['lo']:.3f}, {at[n]['hi']:.3f}]"
                for n in counts
            ]
            print(" | ".join([label, *cells]))
    print(
        "\nloop time per run (median; from the loop's start, building the domain before it "
        "not counted): method | total s | without evaluations s"
    )
    for label, info in summary["methods"].items():
        if "wall_s" in info:
            print(f"{label} | {info['wall_s']:.0f} | {info['wall_s_without_eval']:.0f}")


def wall_time(summary: dict) -> str:
    """`wall time: 332 s from the command's start (the runs 289 s)`: the whole experiment,
    the base domain's reference lines and the figures included, and its runs' part."""
    text = f"wall time: {summary['wall_time_s']:.0f} s from the command's start"
    if summary.get("runs_time_s") is not None:
        text += f" (the runs {summary['runs_time_s']:.0f} s)"
    return text


def print_demo_table(rows: list[dict], summary: dict, out: Path) -> None:
    """The demo's table: per method and query count, the experiment's plotted metrics;
    then its figures (if it drew any) and where its results are (`out`)."""
    metrics = summary["plotted_metrics"]
    over = NO_INTERVAL if len({r["seed"] for r in rows}) < 2 else "mean over seeds"
    print(f"\n{summary['experiment']}: {summary['title']}: {over}")
    print(f"{'method':<28}{'queries':>8}" + "".join(f"{m[5:]:>20}" for m in metrics))
    for label in summary["methods"]:
        counts = sorted({r["n_queries"] for r in rows if r["method"] == label})
        for n in counts:
            vals = []
            for m in metrics:
                v = [
                    r["value"]
                    for r in rows
                    if r["method"] == label and r["metric"] == m and r["n_queries"] == n
                ]
                vals.append(sum(v) / len(v) if v else float("nan"))
            print(f"{label:<28}{n:>8}" + "".join(f"{v:>20.2f}" for v in vals))
    for figure in summary.get("figures", []):
        print(f"figure: {figure}")
    print(f"results: {Path(out) / 'results.csv'}, summary.json beside it")
    print(wall_time(summary))
