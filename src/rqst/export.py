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
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np

from rqst.configs import fingerprint, load_config_file
from rqst.errors import ConfigError
from rqst.progress import plural
from rqst.store import LabelStore
from rqst.types import ABSTAIN

ExportFormat = Literal["csv", "jsonl"]
CSV_FIELDS = ("iteration", "slot", "source", "answered_by", "retracted", "t", "label", "class")


def _rows(run_dir: Path) -> Iterator[dict[str, Any]]:
    """The run's answers, one dict each; the run is opened and checked when this is called
    (not when the first answer is read), so a bad run directory fails before anything is
    written."""
    config = load_config_file(run_dir / "config.json")
    names = config.class_names
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    return _answers(store, names)


def _answers(store: LabelStore, names: Sequence[str]) -> Iterator[dict[str, Any]]:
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


@dataclass
class Exported:
    """What an export wrote: answers to the run's queries, undone answers, and the
    initial data D (iteration -1: one answer per part of D, of `initial_labels` labels)."""

    queries: int = 0
    retracted: int = 0
    initial: int = 0
    initial_labels: int = 0

    @property
    def answers(self) -> int:
        """Every answer written: the queries', the undone ones and D's."""
        return self.queries + self.retracted + self.initial

    def count(self, row: dict[str, Any]) -> None:
        if row["retracted"]:
            self.retracted += 1
        elif row["iteration"] < 0:
            self.initial += 1
            self.initial_labels += len(row["labels"])
        else:
            self.queries += 1

    def describe(self) -> str:
        """What the answers are: `8 queries, 1 undone answer and the initial data: 1
        answer of 110 labels`."""
        parts = [plural(self.queries, "query", "queries")]
        if self.retracted:
            parts.append(plural(self.retracted, "undone answer"))
        if self.initial:
            parts.append(
                f"the initial data: {plural(self.initial, 'answer')} of "
                f"{plural(self.initial_labels, 'label')}"
            )
        return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]


def export_labels(run_dir: Path, fmt: ExportFormat, out: TextIO) -> Exported:
    """Writes every query and label of the run in `run_dir` to `out`.

    csv: one row per labelled transition (`CSV_FIELDS`). jsonl: one object per answer, with
    its labels, class names, who answered, whether it was undone, and its query's states
    (for a query's T transitions, T + 1 rows, or T for single-state queries).

    Returns:
        How many answers were written, of queries, undone and of the initial data.

    Raises:
        ConfigError / StoreError: not a run directory, or a store that is not this run's
            (before anything is written to `out`).
    """
    written = Exported()
    if fmt not in ("csv", "jsonl"):
        raise ConfigError(f"Unknown export format {fmt!r}; choose csv or jsonl.")
    rows = _rows(Path(run_dir))  # checked before the first line is written
    if fmt == "csv":
        writer = csv.DictWriter(out, fieldnames=CSV_FIELDS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            for t, (label, name) in enumerate(zip(row["labels"], row["classes"], strict=True)):
                writer.writerow(
                    {**{k: row[k] for k in CSV_FIELDS[:5]}, "t": t, "label": label, "class": name}
                )
            written.count(row)
    else:
        for row in rows:
            out.write(json.dumps(row) + "\n")
            written.count(row)
    return written
