"""Results files, read and written in one place: a run's `metrics.jsonl`, an
experiment's `results.csv` and a sweep's `results.csv`. The runners (experiments, sweeps)
and the plotting all use this module; the plotting imports none of the runners.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rqst.errors import RqstError

RESULT_FIELDS = ("experiment", "method", "config", "seed", "n_queries", "metric", "value")
"""The columns of an experiment's results.csv."""

SWEEP_FIELDS = ("run", "n_queries", "metric", "value")
"""The last columns of a sweep's results.csv; before them, one column per grid key."""


class ResultsError(RqstError, ValueError):
    """A results file that cannot be read as written; the message names the file and fix."""


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The records of a `metrics.jsonl` (a run directory's, or the file itself).

    Raises:
        ResultsError: a line that is not a JSON record with `n_queries`. An incomplete
            last line (a kill while it was written) gets its own message: delete that
            line and resume, and the evaluation is recomputed. Nothing is modified.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.jsonl"
    lines = path.read_text().splitlines()
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or not isinstance(record.get("n_queries"), int):
                raise ValueError("not a record with an integer n_queries")
        except ValueError as err:
            last = number == len(lines)
            what = "is incomplete (the run was killed while writing it)" if last else "is bad"
            raise ResultsError(
                f"Line {number} of {path} {what}: {err}. Delete that line (the evaluation it "
                f"held is recomputed on `rqst run --resume {path.parent}`); nothing was "
                "changed."
            ) from None
        records.append(record)
    return records


def write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    """Writes results.csv: one row per method × seed × query count × metric."""
    with Path(path).open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_FIELDS)
        writer.writeheader()
        writer.writerows(rows)


def read_results(path: Path) -> list[dict[str, Any]]:
    """Reads results.csv back (numbers as numbers).

    Raises:
        ResultsError: a missing column or a value that is not a number.
    """
    path = Path(path)
    with path.open() as f:
        rows = list(csv.DictReader(f))
    for i, row in enumerate(rows, start=2):
        try:
            row["seed"] = int(row["seed"])
            row["n_queries"] = int(row["n_queries"])
            row["value"] = float(row["value"])
        except (KeyError, TypeError, ValueError) as err:
            raise ResultsError(
                f"Row {i} of {path} is not a results row ({err}); rerun the experiment to "
                "rewrite it."
            ) from None
    return rows


def write_sweep_results(path: Path, keys: Sequence[str], rows: list[dict[str, Any]]) -> None:
    """Writes a sweep's results.csv: a column per grid key (`keys`, in grid order), then
    :data:`SWEEP_FIELDS`; one row per point × evaluation × metric."""
    with Path(path).open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*keys, *SWEEP_FIELDS])
        writer.writeheader()
        writer.writerows(rows)


def is_sweep_results(path: Path) -> bool:
    """Whether `path` is a sweep's results.csv (its header ends with :data:`SWEEP_FIELDS`
    after at least one grid key)."""
    try:
        with Path(path).open(newline="") as f:
            header = next(csv.reader(f), [])
    except OSError:
        return False
    return len(header) > len(SWEEP_FIELDS) and tuple(header[-len(SWEEP_FIELDS) :]) == SWEEP_FIELDS


def read_sweep_results(path: Path) -> tuple[list[str], list[dict[str, Any]]]:
    """Reads a sweep's results.csv back: its grid keys, in grid order, and its rows (grid
    values as the text they were given in, `n_queries` and `value` as numbers).

    Raises:
        ResultsError: a file without a sweep's columns, or a row whose numbers are not.
    """
    path = Path(path)
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames or [])
        rows = list(reader)
    keys = header[: -len(SWEEP_FIELDS)]
    if not keys or tuple(header[-len(SWEEP_FIELDS) :]) != SWEEP_FIELDS:
        raise ResultsError(
            f"{path} is not a sweep's results.csv (its columns should be the grid keys, then "
            f"{', '.join(SWEEP_FIELDS)}; it has {', '.join(header) or 'none'}); run the same "
            "`rqst sweep` command again to rewrite it."
        )
    for i, row in enumerate(rows, start=2):
        try:
            row["n_queries"] = int(row["n_queries"])
            row["value"] = float(row["value"])
        except (TypeError, ValueError) as err:
            raise ResultsError(
                f"Row {i} of {path} is not a sweep's results row ({err}); run the same "
                "`rqst sweep` command again to rewrite it."
            ) from None
    return keys, rows


def mean_stderr(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for a single value)."""
    arr = np.asarray(values, float)
    if arr.size < 2:
        return float(arr.mean()), 0.0
    return float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(arr.size))


def mean_ci(values: Sequence[float], *, level: float = 0.95) -> tuple[float, float, float]:
    """The mean over seeds with Student's t-interval: mean ± t_{n−1} · s / √n.

    Over the 3–10 seeds an experiment runs, the t-interval is the one that holds: on
    normal draws it covers the mean 95% of the time at n = 3, 5 and 10, where a
    percentile bootstrap covers 76%, 85% and 90% (and BCa no better); on skewed draws
    every interval undercovers, the t-interval least (`benchmarks/interval_coverage.py`
    measures all three; `tests/test_results.py` checks it).

    Returns:
        (mean, lower bound, upper bound); a single value gives a zero-width interval.
    """
    if len(values) == 0:
        raise ValueError("mean_ci needs at least one value.")
    mean, se = mean_stderr(list(values))
    if len(values) < 2:
        return mean, mean, mean
    from scipy.stats import t

    half = float(t.ppf(0.5 + level / 2, len(values) - 1)) * se
    return mean, mean - half, mean + half


INTERVAL_NAMES = {"t": "95% t-interval", "bootstrap": "95% percentile bootstrap"}
"""What an experiment summary's `interval` names, as figures and tables say it
(`bootstrap`: summaries written before the t-interval)."""


NO_INTERVAL = "one seed: no interval"
"""What tables and figures say in place of an interval over fewer than two seeds (a
standard error or t-interval of one value is no measure of spread; none is shown)."""
