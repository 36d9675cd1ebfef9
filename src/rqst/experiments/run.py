"""Runs an experiment: every method × seed, in parallel processes, then tables and figures.

Layout under `--out DIR`:
`runs/<method>/seed<k>/` (one run directory each; a finished run is reused, an
unfinished one resumed), `reference.json` (upper/lower reference lines),
`results.csv` (one row per method × seed × query count × metric), `summary.json`
(per method: mean and standard error of each metric at the final query count) and one
PNG per figure.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import math
import multiprocessing as mp
import os
import re
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rqst.configs import RUN_CONFIGS, config_from_dict, config_to_dict
from rqst.experiments.registry import Experiment, get_experiment

RESULT_FIELDS = ("experiment", "method", "config", "seed", "n_queries", "metric", "value")


def slug(text: str) -> str:
    """A file-system-safe name for a legend label."""
    text = text.replace("λ", "lam").replace("∞", "inf").replace("=", "")
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-").lower()


def run_configs(
    exp: Experiment,
    seeds: int,
    out: Path,
    *,
    budget: int | None = None,
    eval_every: int | None = None,
    base: Any = None,
    runs: Path | None = None,
) -> list[tuple[str, Any]]:
    """The (legend label, run config) of every method × seed, under `runs` (default out/runs).

    A run directory is named after the method's config (not its legend label), so
    experiments sharing `runs` reuse identical runs.
    """
    runs = runs or out / "runs"
    base = base or RUN_CONFIGS[exp.domain]()
    loop = base.loop
    if budget is not None:
        loop = replace(loop, budget=budget)
    if eval_every is not None:
        loop = replace(loop, eval_every=eval_every)
    configs = []
    for label, method in exp.methods:
        for seed in range(seeds):
            configs.append(
                (
                    label,
                    replace(
                        base,
                        method=method,
                        loop=replace(loop, seed=seed),
                        run_dir=runs / slug(method.label) / f"seed{seed}",
                        progress=True,
                    ),
                )
            )
    return configs


def _run_one(config_dict: dict[str, Any]) -> list[dict[str, Any]]:
    from rqst.configs import fingerprint, load_config_file
    from rqst.runner import execute, is_complete

    import_domains()
    config = config_from_dict(config_dict)
    run_dir = Path(config.run_dir)
    existing = run_dir / "config.json"
    # A finished run is reused only if it is this config's; otherwise execute() refuses the
    # directory with a clear error instead of silently returning another config's results.
    if existing.exists() and fingerprint(load_config_file(existing)) == fingerprint(config):
        if is_complete(run_dir):
            return read_metrics(run_dir)
        return execute(config, resume=True).records
    return execute(config).records


def import_domains() -> None:
    """Imports every domain package so its configs and experiments register themselves."""
    import importlib

    for name in ("rqst.domains.mnist.run",):
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise


def read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    """The records of a run's metrics.jsonl."""
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_experiment(
    name: str,
    *,
    seeds: int = 3,
    out: Path | None = None,
    workers: int | None = None,
    budget: int | None = None,
    eval_every: int | None = None,
    base: Any = None,
    runs: Path | None = None,
) -> dict[str, Any]:
    """Runs a named experiment end to end and writes its results and figures.

    Args:
        name: e.g. `nav-q1`.
        seeds: seeds per method (0..seeds-1).
        out: output directory (default `runs/experiments/<name>`).
        workers: parallel processes (default: the number of CPU cores, at most 4).
        budget: override the loop budget.
        eval_every: override the evaluation interval.
        base: the run config the methods and seeds are applied to (default: the domain's).
        runs: where the run directories go (default `out/runs`); experiments that share
            methods (nav-q1/q2/q3) can share it, and finished runs are reused.

    Returns:
        The summary (also written to summary.json).
    """
    import_domains()
    exp = get_experiment(name)
    out = Path(out or Path("runs/experiments") / name)
    out.mkdir(parents=True, exist_ok=True)
    configs = run_configs(
        exp, seeds, out, budget=budget, eval_every=eval_every, base=base, runs=runs
    )
    workers = workers or min(os.cpu_count() or 1, 4)
    t0 = time.perf_counter()
    print(f"{name}: {len(configs)} runs on {workers} worker(s) → {out}", file=sys.stderr)
    records = _run_all(configs, workers)
    wall = time.perf_counter() - t0
    reference = _reference(exp, configs[0][1], out) if exp.reference else {}
    rows = results_rows(exp, configs, records)
    write_results(out / "results.csv", rows)
    summary = summarise(exp, rows, reference, wall_s=wall, seeds=seeds)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    from rqst.plotting import draw_experiment

    figures = draw_experiment(out)
    summary["figures"] = [str(p) for p in figures]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _run_all(configs: list[tuple[str, Any]], workers: int) -> list[list[dict[str, Any]]]:
    dicts = [config_to_dict(c) for _, c in configs]
    if workers <= 1:
        return [_run_one(d) for d in dicts]
    # One XLA thread pool per process, so parallel runs do not oversubscribe the cores.
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = (
        flags + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    ).strip()
    try:
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            return list(pool.map(_run_one, dicts))
    finally:
        os.environ["XLA_FLAGS"] = flags


def _reference(exp: Experiment, config: Any, out: Path) -> dict[str, dict[str, float]]:
    path = out / "reference.json"
    if path.exists():
        return json.loads(path.read_text())
    import jax

    from rqst.runner import build_domain

    domain = build_domain(config)
    reference = domain.reference_lines(key=jax.random.key(0))
    path.write_text(json.dumps(reference, indent=2) + "\n")
    return reference


def results_rows(
    exp: Experiment, configs: list[tuple[str, Any]], records: list[list[dict[str, Any]]]
) -> list[dict[str, Any]]:
    """One row per method × seed × query count × metric."""
    rows = []
    for (label, config), recs in zip(configs, records, strict=True):
        for rec in recs:
            for key, value in rec.items():
                if key.startswith(("eval/", "time/")) and isinstance(value, int | float):
                    rows.append(
                        {
                            "experiment": exp.name,
                            "method": label,
                            "config": config.method.label,
                            "seed": config.loop.seed,
                            "n_queries": rec["n_queries"],
                            "metric": key,
                            "value": float(value),
                        }
                    )
    return rows


def write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    """Writes results.csv."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_FIELDS)
        writer.writeheader()
        writer.writerows(rows)


def read_results(path: Path) -> list[dict[str, Any]]:
    """Reads results.csv back (numbers as numbers)."""
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        row["seed"] = int(row["seed"])
        row["n_queries"] = int(row["n_queries"])
        row["value"] = float(row["value"])
    return rows


def mean_stderr(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for a single value)."""
    arr = np.asarray(values, float)
    if arr.size < 2:
        return float(arr.mean()), 0.0
    return float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(arr.size))


def summarise(
    exp: Experiment,
    rows: list[dict[str, Any]],
    reference: dict[str, dict[str, float]],
    *,
    wall_s: float | None = None,
    seeds: int | None = None,
) -> dict[str, Any]:
    """Per method: mean ± standard error of each metric at the final query count."""
    methods: dict[str, Any] = {}
    for label, method in exp.methods:
        mine = [r for r in rows if r["method"] == label]
        if not mine:
            continue
        final = max(r["n_queries"] for r in mine)
        metrics = {}
        for metric in sorted({r["metric"] for r in mine}):
            values = [r["value"] for r in mine if r["metric"] == metric and r["n_queries"] == final]
            mean, se = mean_stderr(values)
            metrics[metric] = {"mean": mean, "stderr": se, "n_seeds": len(values)}
        methods[label] = {"config": method.label, "n_queries": final, "metrics": metrics}
    return {
        "experiment": exp.name,
        "title": exp.title,
        "domain": exp.domain,
        "seeds": seeds,
        "wall_time_s": wall_s,
        "plotted_metrics": list(exp.metrics),
        "methods": methods,
        "reference": reference,
    }
