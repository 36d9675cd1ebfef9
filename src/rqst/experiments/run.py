"""Runs an experiment: every method × seed, in parallel processes, then tables and figures.

Layout under `--out DIR`:
`runs/<method>/seed<k>/` (one run directory each; a finished run is reused, an
unfinished one resumed), `reference.json` (upper/lower reference lines),
`results.csv` (one row per method × seed × query count × metric), `summary.json`
(per method: mean and standard error of each metric at the final query count, and the
full base config of the runs) and one PNG per figure.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import multiprocessing as mp
import os
import re
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from rqst.configs import (
    ConfigError,
    config_from_dict,
    config_to_dict,
    fingerprint,
    load_config_file,
    run_config_class,
)
from rqst.experiments.registry import Experiment, get_experiment
from rqst.results import mean_stderr, read_metrics, write_results


class ExperimentError(ValueError):
    """An experiment that cannot run as asked (e.g. its --out holds another config's runs)."""


def slug(text: str) -> str:
    """A file-system-safe name for a legend label."""
    text = text.replace("λ", "lam").replace("∞", "inf").replace("=", "")
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-").lower()


def run_configs(
    exp: Experiment, seeds: int, out: Path, base: Any, *, runs: Path | None = None
) -> list[tuple[str, Any]]:
    """The (legend label, run config) of every method × seed, under `runs` (default out/runs).

    Args:
        base: the run config the methods and seeds are applied to (`experiment_base`).

    A run directory is named after the method's config (not its legend label), so
    experiments sharing `runs` reuse identical runs.
    """
    runs = runs or out / "runs"
    loop = base.loop
    configs = []
    for label, method in exp.methods:
        for seed in range(loop.seed, loop.seed + seeds):
            config = replace(base, method=method, loop=replace(loop, seed=seed))
            run_dir = runs / slug(config.method.label) / f"seed{seed}"
            configs.append((label, replace(config, run_dir=run_dir)))
    return configs


def experiment_base(
    exp: Experiment, base: Any = None, *, budget: int | None = None, eval_every: int | None = None
) -> Any:
    """The run config every run of `exp` starts from (its domain's default if None)."""
    cls = run_config_class(exp.domain)
    base = base if base is not None else cls()
    if base.domain_name != exp.domain:
        raise ExperimentError(
            f"{exp.name} is a {exp.domain!r} experiment, but its base config is for "
            f"{base.domain_name!r}."
        )
    if budget is not None:
        base = replace(base, loop=replace(base.loop, budget=budget))
    if eval_every is not None:
        base = replace(base, loop=replace(base.loop, eval_every=eval_every))
    return base


def check_existing_runs(configs: list[tuple[str, Any]], out: Path, runs: Path | None) -> None:
    """Refuses, before anything runs, run directories that hold another config's run.

    Raises:
        ExperimentError: naming what differs and what to do (a new --out, or --runs).
    """
    from rqst.runner import config_diff

    clashes = []
    for _, config in configs:
        path = Path(config.run_dir) / "config.json"
        if not path.exists():
            continue
        try:
            existing = load_config_file(path)
        except ConfigError as err:
            raise ExperimentError(f"{err} (a run directory of this experiment).") from err
        if fingerprint(existing) != fingerprint(config):
            clashes.append((config.run_dir, config_diff(existing, config)))
    if clashes:
        run_dir, diff = clashes[0]
        where = runs or out / "runs"
        raise ExperimentError(
            f"{where} already holds {len(clashes)} run(s) of this experiment with a different "
            f"config (e.g. {run_dir}: {', '.join(diff[:4]) or 'another domain'}). Results of "
            "different configs are never mixed: pass a new --out for this config, or "
            "--runs DIR to keep its runs elsewhere. Nothing was changed."
        )


def _run_one(config_dict: dict[str, Any]) -> list[dict[str, Any]]:
    from rqst.runner import execute, is_complete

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
        seeds: seeds per method: base.loop.seed, ..., base.loop.seed + seeds - 1.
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
    exp = get_experiment(name)
    out = Path(out or Path("runs/experiments") / name)
    base = experiment_base(exp, base, budget=budget, eval_every=eval_every)
    configs = run_configs(exp, seeds, out, base, runs=runs)
    check_existing_runs(configs, out, runs)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or min(os.cpu_count() or 1, 4)
    t0 = time.perf_counter()
    print(f"{name}: {len(configs)} runs on {workers} worker(s) → {out}", file=sys.stderr)
    records = _run_all(configs, workers, cache=(runs or out / "runs") / ".xla-cache")
    wall = time.perf_counter() - t0
    reference = _reference(base, out) if exp.reference else {}
    rows = results_rows(exp, configs, records)
    write_results(out / "results.csv", rows)
    summary = summarise(exp, rows, reference, wall_s=wall, seeds=seeds, base=base)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    from rqst.plotting import draw_experiment

    figures = draw_experiment(out)
    summary["figures"] = [str(p) for p in figures]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


WORKER_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false"
"""XLA flags of a parallel worker (XLA aborts on an unknown flag, so each is a real one)."""


def worker_core_sets(workers: int, cores: list[int] | None = None) -> list[list[int]]:
    """The cores each of `workers` parallel processes is pinned to: disjoint slices of the
    cores this process may use (shared round-robin when there are more workers than cores)."""
    cores = sorted(cores if cores is not None else available_cores())
    if workers >= len(cores):
        return [[cores[i % len(cores)]] for i in range(workers)]
    per = len(cores) // workers
    return [cores[i * per : (i + 1) * per] for i in range(workers)]


def available_cores() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def _pin_worker(slots: Any, cache: Path | None = None) -> None:
    """Pool initialiser: pins this worker to its own cores before XLA starts its threads
    (XLA and BLAS size their thread pools by the cores a process may use), and points
    JAX's persistent compilation cache at `cache`."""
    cores = slots.get()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cores)
    if cache is not None:
        enable_compile_cache(cache)


def enable_compile_cache(path: Path, min_compile_time_s: float = 1.0) -> None:
    """Keeps compiled XLA programs that took at least `min_compile_time_s` to compile in
    `path`, so the runs of an experiment compile each program (the agent's episode
    runner, the fits, the synthesisers) once, not once per run. A compiled program is
    the same program: results do not change."""
    import jax

    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_s)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@contextlib.contextmanager
def worker_pool(workers: int, cache: Path | None = None) -> Iterator[cf.ProcessPoolExecutor]:
    """A pool of `workers` spawned processes, each pinned to its own share of the cores,
    started with :data:`WORKER_XLA_FLAGS` and sharing the compilation cache `cache`."""
    ctx = mp.get_context("spawn")
    slots = ctx.Queue()
    for cores in worker_core_sets(workers):
        slots.put(cores)
    flags = os.environ.get("XLA_FLAGS")
    os.environ["XLA_FLAGS"] = f"{flags or ''} {WORKER_XLA_FLAGS}".strip()
    try:
        with cf.ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_pin_worker, initargs=(slots, cache)
        ) as pool:
            yield pool
    finally:
        if flags is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = flags


def worker_report(_: Any = None) -> dict[str, Any]:
    """What a worker process runs with: its cores, XLA flags, and a JAX computation's
    result (a worker whose XLA flags were invalid would have aborted instead)."""
    import jax.numpy as jnp

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {
        "pid": os.getpid(),
        "cores": cores,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax_sum": float(jnp.ones(4).sum()),
    }


def _run_all(
    configs: list[tuple[str, Any]], workers: int, cache: Path | None = None
) -> list[list[dict[str, Any]]]:
    dicts = [config_to_dict(c) for _, c in configs]
    if workers <= 1:
        return [_run_one(d) for d in dicts]
    with worker_pool(workers, cache) as pool:
        return list(pool.map(_run_one, dicts))


def reference_key(base: Any) -> str:
    """What the reference lines depend on: the base config, whatever its method."""
    return fingerprint(replace(base, method=type(base)().method))


def _reference(base: Any, out: Path) -> dict[str, dict[str, float]]:
    """The upper/lower reference lines of `base`, cached in reference.json by its config."""
    path = out / "reference.json"
    key = reference_key(base)
    if path.exists():
        try:
            cached = json.loads(path.read_text())
        except json.JSONDecodeError:
            cached = None
        if isinstance(cached, dict) and cached.get("config") == key:
            return cached["lines"]
    import jax

    from rqst.runner import build_domain

    domain = build_domain(base)
    reference = domain.reference_lines(key=jax.random.key(0))
    path.write_text(json.dumps({"config": key, "lines": reference}, indent=2) + "\n")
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


def summarise(
    exp: Experiment,
    rows: list[dict[str, Any]],
    reference: dict[str, dict[str, float]],
    *,
    wall_s: float | None = None,
    seeds: int | None = None,
    base: Any = None,
) -> dict[str, Any]:
    """Per method: mean ± standard error of each metric at the final query count.

    The summary holds everything plotting needs (methods in order with their λ, metrics,
    figure kind, reference lines) and the full base config of the runs.
    """
    from rqst.configs import to_jsonable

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
        if base is not None:  # as its runs ran it: the domain's method class, λ explicit
            method = replace(base, method=method).method
        methods[label] = {
            "config": method.label,
            "lambdas": to_jsonable(list(method.lambdas)) if method.name == "rqst" else [],
            "n_queries": final,
            "metrics": metrics,
        }
    base_dict = None
    if base is not None:
        base_dict = config_to_dict(base)
        for key in ("run_dir", "method", "user"):
            base_dict.pop(key, None)
    return {
        "experiment": exp.name,
        "title": exp.title,
        "domain": exp.domain,
        "seeds": seeds,
        "wall_time_s": wall_s,
        "kind": exp.kind,
        "plotted_metrics": list(exp.metrics),
        "methods": methods,
        "reference": reference,
        "base_config": base_dict,
    }
