"""Results files, read and written in one place: a run's `metrics.jsonl` and an
experiment's `results.csv`. The experiment runner and the plotting both use this module;
neither imports the other.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

RESULT_FIELDS = ("experiment", "method", "config", "seed", "n_queries", "metric", "value")


class ResultsError(ValueError):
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


def mean_stderr(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for a single value)."""
    arr = np.asarray(values, float)
    if arr.size < 2:
        return float(arr.mean()), 0.0
    return float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(arr.size))
