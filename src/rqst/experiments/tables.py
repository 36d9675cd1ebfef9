"""The tables the command line prints of an experiment's results: its summary (final
mean ± s.e. per method), its curves (mean and interval at every evaluated label count)
and the demo's table."""

from __future__ import annotations

from pathlib import Path

from rqst.results import INTERVAL_NAMES


def print_summary(summary: dict) -> None:
    """Prints the final mean ± s.e. of each plotted metric per method."""
    metrics = summary["plotted_metrics"]
    print(f"\n{summary['experiment']}: {summary['title']}")
    header = ["method", "n"] + [m.removeprefix("eval/") for m in metrics]
    print(" | ".join(header))
    for label, info in summary["methods"].items():
        cells = [label, str(info["n_queries"])]
        for m in metrics:
            stat = info["metrics"].get(m)
            cells.append("-" if stat is None else f"{stat['mean']:.3f} ± {stat['stderr']:.3f}")
        print(" | ".join(cells))
    if summary.get("interval") in INTERVAL_NAMES:
        print_curves(summary)
    for p in summary.get("figures", []):
        print(f"figure: {p}")
    if summary.get("wall_time_s") is not None:
        print(f"wall time: {summary['wall_time_s']:.0f} s")


def print_curves(summary: dict) -> None:
    """Each plotted metric's mean [95% CI] per method at every evaluated label count, and
    each method's median wall time per run."""
    if summary.get("labeller"):
        print(f"labeller: {summary['labeller']}")
    for metric in summary["plotted_metrics"]:
        counts = sorted(
            {p["n"] for info in summary["methods"].values() for p in info["curves"].get(metric, [])}
        )
        name = INTERVAL_NAMES[summary["interval"]]
        print(f"\n{metric.removeprefix('eval/')}: mean [{name} over seeds]")
        print(" | ".join(["method", *(str(n) for n in counts)]))
        for label, info in summary["methods"].items():
            at = {p["n"]: p for p in info["curves"].get(metric, [])}
            cells = [
                f"{at[n]['mean']:.3f} [{at[n]['lo']:.3f}, {at[n]['hi']:.3f}]" if n in at else "-"
                for n in counts
            ]
            print(" | ".join([label, *cells]))
    print("\nwall time per run (median): method | total s | without evaluations s")
    for label, info in summary["methods"].items():
        if "wall_s" in info:
            print(f"{label} | {info['wall_s']:.0f} | {info['wall_s_without_eval']:.0f}")


def print_demo_table(rows: list[dict], summary: dict, out: Path) -> None:
    """The demo's table: per method and query count, the experiment's plotted metrics;
    then its figures (if it drew any) and where its results are (`out`)."""
    metrics = summary["plotted_metrics"]
    print(f"\n{summary['experiment']}: {summary['title']}: mean over seeds")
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
    print(f"wall time: {summary['wall_time_s']:.0f} s")
