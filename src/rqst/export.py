"""`rqst labels export RUN_DIR`: every stored query and label of a run, as CSV or JSON lines.

Read-only: the run's label store is opened read-only and checked against its config.json,
so exporting never changes a run. Abstentions are kept (label -1, class `abstain`), and
each query says who answered it (`simulated`, `terminal`, `web`; empty where a store
written before answerers were recorded does not know). The initial data D is iteration -1.
Answers a person undid are exported too, after the rest, marked `retracted` (their query
was asked again, and its kept answer is among the others).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np

from rqst.configs import fingerprint, load_config_file
from rqst.store import LabelStore
from rqst.types import ABSTAIN

ExportFormat = Literal["csv", "jsonl"]
CSV_FIELDS = ("iteration", "slot", "source", "answered_by", "retracted", "t", "label", "class")


def _rows(run_dir: Path) -> Iterator[dict[str, Any]]:
    from rqst.registry import get_domain

    config = load_config_file(run_dir / "config.json")
    names = get_domain(config.domain_name).class_names
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    who = store.answerers()

    def classes(labels: np.ndarray) -> list[str]:
        return [
            "abstain" if c == ABSTAIN else (names[c] if c < len(names) else str(c))
            for c in labels.tolist()
        ]

    states: dict[tuple[int, int], list] = {}
    for it, slot, query, labels in store.records():
        states[(it, slot)] = np.asarray(query.states, np.float64).tolist()
        yield {
            "iteration": it,
            "slot": slot,
            "source": query.source,
            "answered_by": who.get((it, slot)) or "",
            "retracted": False,
            "labels": labels.tolist(),
            "classes": classes(labels),
            "states": states[(it, slot)],
        }
    for it, slot, source, labels, answered_by in store.retracted():
        yield {
            "iteration": it,
            "slot": slot,
            "source": source,
            "answered_by": answered_by or "",
            "retracted": True,
            "labels": labels.tolist(),
            "classes": classes(labels),
            "states": states.get((it, slot), []),  # the same query, asked again
        }


def export_labels(run_dir: Path, fmt: ExportFormat, out: TextIO) -> int:
    """Writes every query and label of the run in `run_dir` to `out`.

    csv: one row per labelled transition (`CSV_FIELDS`). jsonl: one object per answer, with
    its labels, class names, who answered, whether it was undone, and its query's states
    (for a query's T transitions, T + 1 rows, or T for single-state queries).

    Returns:
        The number of answers written (undone ones included).

    Raises:
        ConfigError / StoreError: not a run directory, or a store that is not this run's.
    """
    n = 0
    if fmt == "csv":
        writer = csv.DictWriter(out, fieldnames=CSV_FIELDS, lineterminator="\n")
        writer.writeheader()
        for row in _rows(run_dir):
            for t, (label, name) in enumerate(zip(row["labels"], row["classes"], strict=True)):
                writer.writerow(
                    {**{k: row[k] for k in CSV_FIELDS[:5]}, "t": t, "label": label, "class": name}
                )
            n += 1
    elif fmt == "jsonl":
        for row in _rows(run_dir):
            out.write(json.dumps(row) + "\n")
            n += 1
    else:
        raise ValueError(f"Unknown export format {fmt!r}; choose csv or jsonl.")
    return n
