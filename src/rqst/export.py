"""`rqst labels export RUN_DIR`: every stored query and label of a run, as CSV or JSON lines.

Read-only: the run's label store is opened read-only and checked against its config.json,
so exporting never changes a run. Abstentions are kept (label -1, class `abstain`), and
each query says who answered it (`simulated`, `terminal`, `web`; empty where a store
written before answerers were recorded does not know). The initial data D is iteration -1.
Answers a person undid are exported too, after the rest, marked `retracted` (their query
was asked again, and its kept answer is among the others).

A run that compared trajectories exports its comparisons after its labelled queries (and
its undone comparisons after its undone labels): each has its `answer` as a word (`A`,
`B`, `equal`, `can't tell`) and its `code` (0, 1, 2, -1), and `steps`, T, each side's
number of transitions; in JSON lines also `a_features` and `b_features`, the sides'
reward-model inputs [T, d]. A CSV of such a run has the columns `answer`, `code` and
`steps` after the others (empty on a label's row, as `t`, `label` and `class` are on a
comparison's); a run without comparisons is exported as before.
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
from rqst.types import ABSTAIN, COMPARISON_ANSWERS

ExportFormat = Literal["csv", "jsonl"]
CSV_FIELDS = ("iteration", "slot", "source", "answered_by", "retracted", "t", "label", "class")
COMPARISON_FIELDS = ("answer", "code", "steps")
"""A CSV's columns after CSV_FIELDS, where the run holds comparisons."""


def _rows(run_dir: Path) -> tuple[Iterator[dict[str, Any]], bool]:
    """The run's answers, one dict each, and whether any is a comparison; the run is opened
    and checked when this is called (not when the first answer is read), so a bad run
    directory fails before anything is written."""
    config = load_config_file(run_dir / "config.json")
    names = config.class_names
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    compared = store.comparison_records()
    retracted = store.retracted_comparisons()
    return _answers(store, names, compared, retracted), bool(compared or retracted)


def _answers(
    store: LabelStore,
    names: Sequence[str],
    compared: Sequence[tuple[Any, ...]] = (),
    retracted: Sequence[tuple[Any, ...]] = (),
) -> Iterator[dict[str, Any]]:
    """Labelled queries, comparisons, undone labels, undone comparisons, in that order."""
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
    sides: dict[tuple[int, int], tuple[int, list, list]] = {}
    for it, slot, pair, answer, answered_by in compared:
        a = np.asarray(pair.a.features, np.float64).tolist()
        sides[(it, slot)] = (pair.steps, a, np.asarray(pair.b.features, np.float64).tolist())
        yield _comparison(it, slot, pair.source, answered_by, False, answer, sides[(it, slot)])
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
    for it, slot, source, answer, answered_by in retracted:  # asked again at the same slot
        side: tuple[int | None, list, list] = sides.get((it, slot), (None, [], []))
        yield _comparison(it, slot, source, answered_by, True, answer, side)


def _comparison(
    it: int,
    slot: int,
    source: str,
    answered_by: str | None,
    retracted: bool,
    answer: int,
    sides: tuple[int | None, list, list],
) -> dict[str, Any]:
    steps, a, b = sides
    return {
        "iteration": it,
        "slot": slot,
        "source": source,
        "answered_by": answered_by or "",
        "retracted": retracted,
        "answer": COMPARISON_ANSWERS.get(answer, str(answer)),
        "code": answer,
        "steps": steps,
        "a_features": a,
        "b_features": b,
    }


@dataclass
class Exported:
    """What an export wrote: answers to the run's queries, undone answers, and the
    initial data D (iteration -1: one answer per part of D, of `initial_labels` labels)."""

    queries: int = 0
    retracted: int = 0
    initial: int = 0
    initial_labels: int = 0
    comparisons: int = 0

    @property
    def answers(self) -> int:
        """Every answer written: the queries', the comparisons', the undone ones and D's."""
        return self.queries + self.comparisons + self.retracted + self.initial

    def count(self, row: dict[str, Any]) -> None:
        if row["retracted"]:
            self.retracted += 1
        elif "answer" in row:
            self.comparisons += 1
        elif row["iteration"] < 0:
            self.initial += 1
            self.initial_labels += len(row["labels"])
        else:
            self.queries += 1

    def describe(self) -> str:
        """What the answers are: `8 queries, 1 undone answer and the initial data: 1
        answer of 110 labels` (and `4 comparisons` after the queries, where there are any;
        `0 queries` is left out then)."""
        parts = []
        if self.queries or not self.comparisons:
            parts.append(plural(self.queries, "query", "queries"))
        if self.comparisons:
            parts.append(plural(self.comparisons, "comparison"))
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

    csv: one row per labelled transition (`CSV_FIELDS`), and one per comparison (with
    `COMPARISON_FIELDS` after them). jsonl: one object per answer, with its labels, class
    names, who answered, whether it was undone, and its query's states (for a query's T
    transitions, T + 1 rows, or T for single-state queries); a comparison's with its
    answer and its sides' features instead (see the module's notes).

    Returns:
        How many answers were written, of queries, comparisons, undone and of the initial
        data.

    Raises:
        ConfigError / StoreError: not a run directory, or a store that is not this run's
            (before anything is written to `out`).
    """
    written = Exported()
    if fmt not in ("csv", "jsonl"):
        raise ConfigError(f"Unknown export format {fmt!r}; choose csv or jsonl.")
    rows, compared = _rows(Path(run_dir))  # checked before the first line is written
    if fmt == "csv":
        fields = CSV_FIELDS + COMPARISON_FIELDS if compared else CSV_FIELDS
        writer = csv.DictWriter(out, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            if "answer" in row:
                writer.writerow({k: row[k] for k in (*CSV_FIELDS[:5], *COMPARISON_FIELDS)})
            else:
                for t, (label, name) in enumerate(zip(row["labels"], row["classes"], strict=True)):
                    writer.writerow(
                        {**{k: row[k] for k in CSV_FIELDS[:5]}, "t": t, "label": label,
                         "class": name}
                    )  # fmt: skip
            written.count(row)
    else:
        for row in rows:
            out.write(json.dumps(row) + "\n")
            written.count(row)
    return written
