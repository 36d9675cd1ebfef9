"""Runs an experiment: a named sweep (its methods × seeds) plus its tables and figures.

An experiment's runs run as any sweep's do (`rqst.sweep.run_points`, on the local process
pool or Ray), with the same progress line, `sweep.log`, reuse of finished runs and resume of
unfinished ones. Layout under `--out DIR`:
`runs/<method>/seed<k>/` (one run directory each, named by `method_dir_name`),
`reference.json` (upper/lower reference lines), `results.csv` (one row per method × seed
× query count × metric), `summary.json` (per method: mean and standard error of each
metric at the final query count, and the full base config of the runs), `sweep.log` and
one PNG per figure.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rqst.backends import Backend, Workers, worker_count
from rqst.configs import (
    ConfigError,
    config_to_dict,
    fingerprint,
    load_config_file,
    run_config_class,
)
from rqst.experiments.registry import get_experiment
from rqst.experiments.spec import Experiment
from rqst.results import mean_ci, mean_stderr, write_results
from rqst.sweep import (
    SweepError,
    check_existing_runs,
    failure,
    reference_lines,
    run_points,
    slug,
)

ExperimentError = SweepError
"""An experiment that cannot run as asked (it is a sweep: e.g. its --out holds another
config's runs, or some of its runs failed)."""


def select_methods(exp: Experiment, picks: tuple[str, ...]) -> Experiment:
    """`exp` with only the methods `picks` names (1-based numbers or legend labels), in
    the experiment's order; all of them for none.

    Raises:
        ExperimentError: a pick that names none of the methods.
    """
    if not picks:
        return exp
    labels = [label for label, _ in exp.methods]
    chosen = set()
    for pick in picks:
        if pick.isdigit() and 1 <= int(pick) <= len(labels):
            chosen.add(labels[int(pick) - 1])
        elif pick in labels:
            chosen.add(pick)
        else:
            listed = "; ".join(f"{i} {label}" for i, label in enumerate(labels, 1))
            raise ExperimentError(
                f"{exp.name} has no method {pick!r}; give a number or a label: {listed}."
            )
    return replace(exp, methods=tuple(m for m in exp.methods if m[0] in chosen))


def run_configs(
    exp: Experiment, seeds: int, out: Path, base: Any, *, runs: Path | None = None
) -> list[tuple[str, Any]]:
    """The (legend label, run config) of every method × seed, under `runs` (default out/runs).

    Args:
        base: the run config the methods and seeds are applied to (`experiment_base`).

    A run directory is named after the method's config (`method_dir_name`, not its legend
    label), so experiments sharing `runs` reuse identical runs. A run of this config found
    under the name directories had before diversity and the options the method's label
    leaves out were in it (`slug(method.label)`) is used where it is.
    """
    runs = runs or out / "runs"
    loop = base.loop
    configs = []
    for label, method in exp.methods:
        for seed in range(loop.seed, loop.seed + seeds):
            config = replace(base, method=method, loop=replace(loop, seed=seed))
            run_dir = runs / method_dir_name(config.method) / f"seed{seed}"
            earlier = runs / slug(config.method.label) / f"seed{seed}" / "config.json"
            if earlier.parent != run_dir and not run_dir.exists() and _holds(earlier, config):
                run_dir = earlier.parent
            configs.append((label, replace(config, run_dir=run_dir)))
    return configs


def _holds(config_path: Path, config: Any) -> bool:
    """Whether `config_path` is the config.json of a run of `config`."""
    try:
        return config_path.exists() and fingerprint(load_config_file(config_path)) == fingerprint(
            config
        )
    except ConfigError:
        return False


_LABELLED = ("name", "afs", "lam", "af_lams", "prior_scale", "bootstrap")
"""The method options its label names (`MethodConfig.label`, but for diversity's `β`)."""


def method_dir_name(method: Any) -> str:
    """A run directory's name for a method (λ resolved): its label made safe for a path
    (`rqst-u-pos-neg-n-lam0`, `mpc-rollout-prior1-boot`), then each other option set away
    from its default, by name (`rqst-u-pos-neg-n-lam0-diversity1`), so two methods that
    differ anywhere get different directories."""
    parts = [slug(replace(method, diversity=0.0).label)]
    defaults = type(method)()
    for f in dataclasses.fields(method):
        value = getattr(method, f.name)
        if f.name in _LABELLED or value == getattr(defaults, f.name):
            continue
        if isinstance(value, bool):
            parts.append(f.name if value else f"no-{f.name}")
        elif isinstance(value, tuple):
            parts.append(f.name + "-".join(_number(v) for v in value))
        else:
            parts.append(f.name + _number(value))
    return slug("-".join(parts))


def _number(value: Any) -> str:
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:g}"
    return str(value)


def with_feedback(exp: Experiment, feedback: str | None) -> Experiment:
    """`exp` with every method asking for `feedback` (None: unchanged); an experiment of
    comparisons also scores R̂'s ranking of the held-out trajectories."""
    if feedback is None:
        return exp
    methods = tuple(
        (label, replace(m, feedback=feedback))  # type: ignore[arg-type]  # checked by MethodConfig
        for label, m in exp.methods
    )
    return replace(exp, methods=methods, ranking=exp.ranking or feedback != "labels")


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
    elif exp.eval_at and not base.loop.eval_at:
        at = tuple(n for n in exp.eval_at if n <= base.loop.budget)
        base = replace(base, loop=replace(base.loop, eval_at=at))
    if exp.ranking:
        base = replace(base, loop=replace(base.loop, ranking=True))
    return base


def run_experiment(
    name: str,
    *,
    seeds: int = 3,
    out: Path | None = None,
    workers: int = 0,
    budget: int | None = None,
    eval_every: int | None = None,
    base: Any = None,
    runs: Path | None = None,
    backend: Backend = "local",
    ray_address: str | None = None,
    methods: tuple[str, ...] = (),
    feedback: str | None = None,
    started: float | None = None,
) -> dict[str, Any]:
    """Runs a named experiment end to end and writes its results and figures.

    Args:
        name: e.g. `nav-q1`.
        seeds: seeds per method: base.loop.seed, ..., base.loop.seed + seeds - 1.
        out: output directory (default `runs/experiments/<name>`).
        workers: parallel processes, or the CPUs of a local Ray (0: one per core; never
            more than the runs).
        budget: override the loop budget.
        eval_every: override the evaluation interval.
        base: the run config the methods and seeds are applied to (default: the domain's).
        runs: where the run directories go (default `out/runs`); experiments that share
            methods (nav-q1/q2/q3) can share it, and finished runs are reused.
        backend, ray_address: where the runs run (`rqst.backends.Workers`).
        methods: run only these methods, by 1-based number or legend label (empty: all).
        feedback: ask every method for this feedback (`MethodConfig.feedback`); None:
            as each method says.
        started: when the command began (`time.perf_counter()`; default: this call), the
            start of the summary's `wall_time_s`.

    Returns:
        The summary (also written to summary.json): `wall_time_s` from `started` to the
        figures drawn (the reference lines and figures included), `runs_time_s` the
        runs' part of it.
    """
    started = time.perf_counter() if started is None else started
    exp = with_feedback(select_methods(get_experiment(name), methods), feedback)
    out = Path(out or Path("runs/experiments") / name)
    base = experiment_base(exp, base, budget=budget, eval_every=eval_every)
    configs = run_configs(exp, seeds, out, base, runs=runs)
    where = runs or out / "runs"
    check_existing_runs(
        [c for _, c in configs], where, "pass a new --out for this config, or --runs DIR to "
        "keep its runs elsewhere"
    )  # fmt: skip
    workers = worker_count(workers, len(configs))
    labels = [{"method": label, "seed": str(c.loop.seed)} for label, c in configs]
    t0 = time.perf_counter()
    with Workers(backend, workers, ray_address, cache=where / ".xla-cache") as pool:
        out.mkdir(parents=True, exist_ok=True)
        print(f"{name}: {len(configs)} runs on {pool.describe()} → {out}", file=sys.stderr)
        done, failed = run_points(labels, [c for _, c in configs], pool, out / "sweep.log",
                                  exp.domain)  # fmt: skip
    runs_s = time.perf_counter() - t0
    if failed:
        kept = "No results or figures were written."
        raise failure(labels, failed, out, kept, "rqst experiment")
    records = [done[i] for i in range(len(configs))]
    reference = reference_lines(base, out) if exp.reference else {}
    rows = results_rows(exp, configs, records)
    write_results(out / "results.csv", rows)
    summary = summarise(exp, rows, reference, seeds=seeds, base=base)
    summary["runs_time_s"] = runs_s
    summary["wall_time_s"] = time.perf_counter() - started  # so far; redone after the figures
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    from rqst.plotting import draw_experiment

    figures = draw_experiment(out)
    summary["figures"] = [str(p) for p in figures]
    summary["wall_time_s"] = time.perf_counter() - started
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _curves(rows: list[dict[str, Any]], metrics: tuple[str, ...], final: int) -> dict[str, Any]:
    """A method's mean and 95% t-interval over seeds of each metric at every evaluated
    label count, and its loop time per run (median over seeds of `time/elapsed_s` at the
    end, from the loop's start, the domain's build before it not counted; without
    evaluations too)."""
    curves: dict[str, list[dict[str, float]]] = {}
    for metric in metrics:
        points = []
        for n in sorted({r["n_queries"] for r in rows if r["metric"] == metric}):
            values = [r["value"] for r in rows if r["metric"] == metric and r["n_queries"] == n]
            mean, lo, hi = mean_ci(values)
            points.append({"n": n, "mean": mean, "lo": lo, "hi": hi, "n_seeds": len(values)})
        curves[metric] = points
    wall, work = [], []
    for seed in sorted({r["seed"] for r in rows}):
        mine = [r for r in rows if r["seed"] == seed]
        total = [
            r["value"] for r in mine if r["metric"] == "time/elapsed_s" and r["n_queries"] == final
        ]
        evals = sum(r["value"] for r in mine if r["metric"] == "time/eval_s")
        if total:
            wall.append(total[0])
            work.append(total[0] - evals)
    if not wall:
        return {"curves": curves}
    return {
        "curves": curves,
        "wall_s": float(np.median(wall)),
        "wall_s_without_eval": float(np.median(work)),
    }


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
        if exp.interval == "t":
            methods[label].update(_curves(mine, exp.metrics, final))
    base_dict = None
    if base is not None:
        base_dict = config_to_dict(base)
        for key in ("run_dir", "method", "user"):
            base_dict.pop(key, None)
    labeller = getattr(base, "labeller", None)
    return {
        "experiment": exp.name,
        "title": exp.title,
        "domain": exp.domain,
        "interval": exp.interval,
        "labeller": None if labeller is None else labeller.label,
        "seeds": seeds,
        "wall_time_s": wall_s,
        "kind": exp.kind,
        "plotted_metrics": list(exp.metrics),
        "methods": methods,
        "reference": reference,
        "base_config": base_dict,
    }
