"""`rqst sweep DOMAIN --grid KEY=V1,V2 ... --out DIR`: one run per point of a grid.

A grid is a list of axes, each a dotted run-config option and its values:
`method.lam=0,0.1,1,inf` (a list) or `loop.seed=0..4` (an inclusive integer range). Every
point of their product is one run, its config the base (`rqst run DOMAIN` options) with
the point's values set exactly as `rqst run` would parse them, so a value means the same
in a sweep as on the command line. Runs go to `OUT/runs/<point>/`; a finished run is
reused and an unfinished one resumed (a re-run of the same command skips what is done).
Results: `OUT/results.csv`, one row per point × evaluation × metric, with a column per
grid key; `OUT/sweep.log`, a line per run as it ends.

`run_points` is the one way runs run, on any backend (`rqst.backends`): the paper's
experiments (`rqst experiment`) are named sweeps through it, their grid the experiment's
methods × seeds, plus their figures.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import json
import math
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rqst.backends import Backend, Workers, worker_count
from rqst.configs import RunConfig, config_to_dict, fingerprint, not_fingerprinted
from rqst.errors import RqstError
from rqst.progress import Bar
from rqst.results import write_sweep_results

_RANGE = re.compile(r"^(-?\d+)\.\.(-?\d+)$")


class SweepError(RqstError, ValueError):
    """A grid that cannot be run as given; names the problem and the fix."""


@dataclasses.dataclass(frozen=True)
class Axis:
    """One grid axis: a dotted option (`method.lam`) and the values it takes, as text."""

    key: str
    values: tuple[str, ...]


def parse_grid(specs: Sequence[str]) -> list[Axis]:
    """`KEY=V1,V2,...` or `KEY=A..B` (integers, inclusive) per axis.

    Raises:
        SweepError: an empty grid, an axis without `=`, values or a key, a repeated key,
            or a range whose ends are not integers or run backwards.
    """
    if not specs:
        raise SweepError(
            "The grid is empty: give at least one axis, e.g. --grid method.lam=0,1 loop.seed=0..2."
        )
    axes: list[Axis] = []
    for spec in specs:
        key, eq, text = spec.partition("=")
        key, text = key.strip(), text.strip()
        if not eq or not key or not text:
            raise SweepError(f"Grid axis {spec!r} is not KEY=V1,V2,... or KEY=A..B.")
        if ".." in text:
            match = _RANGE.match(text)
            if match is None:
                raise SweepError(
                    f"Grid axis {spec!r}: a range is two integers, A..B (e.g. loop.seed=0..4)."
                )
            first, last = int(match[1]), int(match[2])
            if last < first:
                raise SweepError(f"Grid axis {spec!r}: the range {first}..{last} is empty.")
            values = tuple(str(v) for v in range(first, last + 1))
        else:
            values = tuple(v.strip() for v in text.split(","))
            if any(not v for v in values):
                raise SweepError(f"Grid axis {spec!r} has an empty value.")
        if key in {a.key for a in axes}:
            raise SweepError(f"Grid key {key!r} is given twice.")
        axes.append(Axis(key, values))
    return axes


def check_keys(cls: type, axes: Sequence[Axis]) -> None:
    """Every grid key must name a field of the run config (dotted into nested ones) that
    changes results: one of the fingerprint's (fields declared with `rqst.configs.SHOWN` are not).

    Raises:
        SweepError: naming the unknown part and the fields there are at that level, or a
            key that does not change results and the keys that do.
    """
    for axis in axes:
        node: Any = cls()
        parts = axis.key.split(".")
        for depth, part in enumerate(parts):
            name = part.replace("-", "_")
            names = [f.name for f in dataclasses.fields(node)] if _is_config(node) else []
            if name not in names:
                where = ".".join(parts[:depth]) or "the run config"
                raise SweepError(
                    f"Unknown grid key {axis.key!r}: {where} has no field {part!r}"
                    + (f"; it has {', '.join(names)}." if names else ".")
                )
            if depth == 0 and name in not_fingerprinted(cls):
                raise SweepError(
                    f"Grid key {axis.key!r} cannot vary: it does not change results "
                    f"({', '.join(not_fingerprinted(cls))} only change how a run is shown or "
                    "labelled, or where it is written; a sweep puts each run in "
                    "OUT/runs/<point>), so every point would be the same run. A grid varies "
                    f"options that change results: {results_keys(cls)}."
                )
            node = getattr(node, name)
        if _is_config(node):
            raise SweepError(
                f"Grid key {axis.key!r} names a group of options; name one of its fields "
                f"({', '.join(f.name for f in dataclasses.fields(node))})."
            )


def results_keys(cls: type) -> str:
    """The run-config options a grid may vary, as text: `method.*, loop.*, nav.*, ...`
    (a group's every field; `rqst run DOMAIN --help` lists them)."""
    config = cls()
    keys = [
        f.name + (".*" if _is_config(getattr(config, f.name)) else "")
        for f in dataclasses.fields(config)
        if f.name not in not_fingerprinted(cls)
    ]
    return (
        ", ".join(keys) + f" (a field of each group; `rqst run {domain_of(cls)} --help` lists them)"
    )


def _is_config(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def point_name(point: dict[str, str]) -> str:
    """A run directory's name for a grid point: `lam0.1-seed2`, `rqst-seed0`."""
    parts = [
        value if key.endswith(".name") else f"{key.split('.')[-1]}{value}"
        for key, value in point.items()
    ]
    return slug("-".join(parts)) or "point"


def points(axes: Sequence[Axis]) -> list[dict[str, str]]:
    """Every point of the grid, the first axis varying slowest."""
    return [
        dict(zip((a.key for a in axes), combo, strict=True))
        for combo in itertools.product(*(a.values for a in axes))
    ]


def point_config(cls: type, base_args: Sequence[str], point: dict[str, str], run_dir: Path):
    """The run config of one point: `rqst run DOMAIN BASE_ARGS --KEY VALUE ...`, parsed
    exactly as `rqst run` parses it.

    Raises:
        SweepError: a value the option does not take, with the parser's reason.
    """
    import tyro

    argv = [*base_args]
    for key, value in point.items():
        argv += [f"--{key.replace('_', '-')}", *_values(value)]
    argv += ["--run-dir", str(run_dir)]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=argv)
    except SystemExit:
        # tyro's message is a box (or, off a terminal, rules of dashes): a title, the
        # reason, then the option's help text.
        lines = [line.strip(" │|╭╰╮╯─") for line in err.getvalue().splitlines()[1:]]
        reason = []
        for line in lines:
            if line.startswith(("Argument helptext", "For full", "Arguments similar")):
                break
            if line.strip("-─ ") and not line.startswith("usage"):
                reason.append(line)
        raise SweepError(
            f"The grid point {point} is not a valid run: {_sentences(' '.join(reason))} "
            f"(`rqst run {domain_of(cls)} --help` lists the options and their values)."
        ) from None
    except (ValueError, TypeError) as error:
        raise SweepError(f"The grid point {point} is not a valid run: {error}") from None


def _sentences(text: str, limit: int = 600) -> str:
    """`text`, or its whole sentences that fit in `limit` characters and an ellipsis: a
    message is never cut inside a quote or a parenthesis."""
    if len(text) <= limit:
        return text
    end = text.rfind(". ", 0, limit)
    return (text[: end + 1] if end > 0 else text[:limit].rsplit(" ", 1)[0]) + " …"


def domain_of(cls: type[RunConfig]) -> str:
    """The domain name a run-config class is for."""
    return cls.domain_class.name


def _values(value: str) -> list[str]:
    """A tuple option's items are separated by `/` in a grid (`method.afs=u/n,u/pos`)."""
    return value.split("/") if "/" in value else [value]


def run_sweep(
    domain: str,
    grid: Sequence[str],
    out: Path,
    *,
    base_args: Sequence[str] = (),
    workers: int = 0,
    backend: Backend = "local",
    ray_address: str | None = None,
    reference: bool = False,
) -> list[dict[str, Any]]:
    """Runs every point of `grid` on `domain` and writes `out/results.csv`.

    Args:
        workers: local processes, or the CPUs of the local Ray started when
            `ray_address` is None (0: one per core; never more than the points).
        backend: `local` (this machine's processes) or `ray` (one Ray task per run;
            `ray_address` joins a running cluster: `auto`, `HOST:PORT` or `ray://...`).
            A cluster's workers must see `out` (a shared filesystem).
        reference: also compute the domain's reference lines (upper/lower bounds) of the
            base config into `out/reference.json`, as an experiment does, for the
            figure; only for a grid of `method.*` options and seeds, whose points share
            them.

    Returns:
        The results rows.

    Raises:
        SweepError: a bad grid or value, or `reference` with a grid key that changes
            the reference lines (before anything is written), or runs that failed
            (after every other run has finished; their errors are in sweep.log).
        BackendError: a backend that cannot be used (before anything is written).
    """
    from rqst.configs import run_config_class

    cls = run_config_class(domain)
    axes = parse_grid(grid)
    check_keys(cls, axes)
    grid_points = points(axes)
    names = [point_name(p) for p in grid_points]
    if len(set(names)) != len(names):
        raise SweepError("Two grid points give the same run directory name; rename a value.")
    configs = [
        point_config(cls, base_args, p, out / "runs" / name)
        for p, name in zip(grid_points, names, strict=True)
    ]
    check_existing_runs(configs, out / "runs", "pass a new --out for this sweep")
    if reference:
        varied = [a.key for a in axes if not a.key.startswith("method.") and not _is_seed(a.key)]
        if varied:
            raise SweepError(
                f"--reference draws one set of reference lines for the whole sweep, but its "
                f"grid varies {', '.join(varied)}, which changes them; drop --reference, or "
                "vary only method.* options and seeds. Nothing was run."
            )
    workers = worker_count(workers, len(configs))
    with Workers(backend, workers, ray_address, cache=out / "runs" / ".xla-cache") as pool:
        out.mkdir(parents=True, exist_ok=True)
        records, failed = run_points(grid_points, configs, pool, out / "sweep.log", domain)
    rows = sweep_rows(axes, list(zip(grid_points, configs, strict=True)), records)
    write_sweep_results(out / "results.csv", [a.key for a in axes], rows)
    if reference and not failed:
        reference_lines(point_config(cls, base_args, {}, out / "runs"), out)
    if failed:
        kept = f"The others' results are in {out / 'results.csv'}."
        raise failure(grid_points, failed, out, kept, "rqst sweep")
    return rows


def run_points(
    labels: Sequence[dict[str, str]],
    configs: Sequence[Any],
    pool: Workers,
    log_path: Path,
    domain: str,
) -> tuple[dict[int, list[dict[str, Any]]], dict[int, str]]:
    """Runs (or reuses, or resumes) every config on `pool`, with the sweep's progress line
    and a line per run in `log_path` as each ends; `labels[i]` names run i in both.

    Returns:
        `(records, failed)`: each finished run's metrics records and each failed run's
        error, by index. A failure does not stop the other runs.
    """
    from rqst.registry import get_domain

    metric = get_domain(domain).domain_class.headline_metric
    records: dict[int, list[dict[str, Any]]] = {}
    failed: dict[int, str] = {}
    dicts = [config_to_dict(c) for c in configs]
    with log_path.open("a") as log:
        status = SweepProgress(len(configs), pool.workers, metric, log)
        try:
            for i, result in pool.each(run_or_resume, dicts, name="rqst-run"):
                try:
                    records[i] = result()
                except Exception as err:  # a run's failure: reported, kept apart
                    # (a Ray error's text is its traceback: the last line says why)
                    why = (str(err).strip().splitlines() or [""])[-1]
                    failed[i] = f"{type(err).__name__}: {why}"
                    status.failed(labels[i], failed[i])
                else:
                    status.finished(labels[i], records[i])
        finally:
            status.close()
    return records, failed


def failure(
    labels: Sequence[dict[str, str]], failed: dict[int, str], out: Path, kept: str, command: str
) -> SweepError:
    """The error of a sweep some of whose runs failed: how many, the first's reason, where
    the rest went, and how to retry."""
    first = min(failed)
    return SweepError(
        f"{len(failed)} of {len(labels)} runs failed (e.g. {_point_text(labels[first])}: "
        f"{failed[first]}); see {out / 'sweep.log'}. {kept} Run the same `{command}` command "
        "again to retry the failed runs (finished ones are reused)."
    )


def run_or_resume(config_dict: dict[str, Any]) -> list[dict[str, Any]]:
    """One run of a sweep, wherever it runs: a finished run of this config is reused, an
    unfinished one resumed from its label store (a retried job never asks a label twice),
    a new one started. Returns its metrics records."""
    from rqst.configs import config_from_dict, fingerprint, load_config_file
    from rqst.results import read_metrics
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


def check_existing_runs(configs: Sequence[Any], where: Path, fix: str) -> None:
    """Refuses, before anything runs, run directories that hold another config's run.

    Raises:
        SweepError: naming what differs and `fix`, what to do instead.
    """
    from rqst.configs import ConfigError, fingerprint, load_config_file
    from rqst.runner import config_diff

    clashes = []
    for config in configs:
        path = Path(config.run_dir) / "config.json"
        if not path.exists():
            continue
        try:
            existing = load_config_file(path)
        except ConfigError as err:
            raise SweepError(f"{err} (a run directory of this sweep).") from err
        if fingerprint(existing) != fingerprint(config):
            clashes.append((config.run_dir, config_diff(existing, config)))
    if clashes:
        run_dir, diff = clashes[0]
        raise SweepError(
            f"{where} already holds {len(clashes)} run(s) with a different config (e.g. "
            f"{run_dir}: {', '.join(diff[:4]) or 'another domain'}). Results of different "
            f"configs are never mixed: {fix}. Nothing was changed."
        )


def _is_seed(key: str) -> bool:
    """Whether a grid key is a seed (`loop.seed`): averaged over, never a line of its own."""
    return key.replace("-", "_").split(".")[-1] == "seed"


def slug(text: str) -> str:
    """A file-system-safe name for a legend label or a grid point."""
    text = text.replace("λ", "lam").replace("∞", "inf").replace("=", "")
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-").lower()


def reference_key(base: Any) -> str:
    """What the reference lines depend on: the base config, whatever its method (the
    default method, asking for the base's kind of feedback: the budget of a run of
    comparisons need not be a multiple of the query length)."""
    method = dataclasses.replace(type(base)().method, feedback=base.method.feedback)
    return fingerprint(dataclasses.replace(base, method=method))


def reference_lines(base: Any, out: Path) -> dict[str, dict[str, float]]:
    """The upper/lower reference lines of `base` (an experiment's or a sweep's base run
    config), cached in `out/reference.json` by `reference_key(base)`."""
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


class SweepProgress:
    """The whole sweep on the one progress line (runs done, running and failed, and the
    latest run's headline metric), and a line per run in the log as it ends."""

    def __init__(self, total: int, workers: int, metric: str | None, log: Any) -> None:
        self.total, self.workers, self.metric, self.log = total, max(1, workers), metric, log
        self.done = self.failures = 0
        self.latest = ""
        self.bar = Bar("sweep", total, "runs finished", every_s=math.inf)
        self._show()

    def finished(self, point: dict[str, str], records: list[dict[str, Any]]) -> None:
        self.done += 1
        value = records[-1].get(self.metric) if records and self.metric else None
        shown = f" {self.metric}={value:.4g}" if isinstance(value, int | float) else ""
        self.latest = _point_text(point) + shown
        self._log(f"done {self.latest}")

    def failed(self, point: dict[str, str], why: str) -> None:
        self.failures += 1
        self._log(f"FAILED {_point_text(point)}: {why}")

    def _log(self, text: str) -> None:
        self.log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}\n")
        self.log.flush()
        self._show()

    def _show(self) -> None:
        left = self.total - self.done - self.failures
        figures = {"running": str(min(left, self.workers)), "failed": str(self.failures)}
        if self.latest:
            figures["latest:"] = self.latest
        self.bar.update(self.done + self.failures, figures, force=True)

    def close(self) -> None:
        self.bar.close()


def _point_text(point: dict[str, str]) -> str:
    return " ".join(f"{k}={v}" for k, v in point.items())


def sweep_rows(
    axes: Sequence[Axis], configs: Sequence[tuple[dict[str, str], Any]], records: dict
) -> list[dict[str, Any]]:
    """One row per point × evaluation × metric, in grid order: the eval/ metrics, which
    the same runs give on any backend (timings stay in each run's metrics.jsonl)."""
    rows = []
    for i, (point, config) in enumerate(configs):
        for rec in records.get(i, []):
            for key, value in rec.items():
                if key.startswith("eval/") and isinstance(value, int | float):
                    rows.append(
                        {
                            **point,
                            "run": Path(config.run_dir).name,
                            "n_queries": rec["n_queries"],
                            "metric": key,
                            "value": float(value),
                        }
                    )
    return rows
