"""A durable, append-only store of queries and labels (SQLite).

Every label is committed before the loop uses it; a query and all its labels are
written in one transaction, so a killed run leaves either the whole query or none of it.
"""

from __future__ import annotations

import io
import json
import sqlite3
from collections.abc import Iterator
from contextlib import closing, contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from rqst.types import ABSTAIN, LabelledSet, Query

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS queries (
    id INTEGER PRIMARY KEY,
    iteration INTEGER NOT NULL,
    slot INTEGER NOT NULL,
    source TEXT NOT NULL,
    features BLOB NOT NULL,
    embeds BLOB NOT NULL,
    states BLOB NOT NULL,
    info TEXT NOT NULL,
    segments BLOB,
    UNIQUE (iteration, slot)
);
CREATE TABLE IF NOT EXISTS labels (
    query_id INTEGER NOT NULL REFERENCES queries(id),
    t INTEGER NOT NULL,
    label INTEGER NOT NULL,
    PRIMARY KEY (query_id, t)
);
"""


class StoreError(RuntimeError):
    """The label store is unreadable or belongs to another configuration."""


class InvalidLabelError(ValueError):
    """A user's answer is not a valid label for the query."""


def _pack(x: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(x), allow_pickle=False)
    return buf.getvalue()


def _unpack(b: bytes) -> np.ndarray:
    return np.load(io.BytesIO(b), allow_pickle=False)


def validate_labels(query: Query, labels: Any, n_classes: int) -> np.ndarray:
    """Checks a user's answer: T integers, each a class index or ABSTAIN (-1).

    Raises:
        InvalidLabelError: naming what was wrong and what is accepted.
    """
    arr = np.asarray(labels)
    if arr.shape != (query.length,):
        raise InvalidLabelError(
            f"Expected {query.length} labels (one per transition) for a query from "
            f"{query.source!r}, got shape {arr.shape}."
        )
    if arr.dtype.kind not in "iu" and not (
        arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))
    ):
        raise InvalidLabelError(f"Labels must be integers, got {arr.tolist()}.")
    arr = arr.astype(np.int64)
    bad = (arr < ABSTAIN) | (arr >= n_classes)
    if np.any(bad):
        raise InvalidLabelError(
            f"Labels must be class indices 0..{n_classes - 1} or {ABSTAIN} (abstain); got "
            f"{arr[bad].tolist()}."
        )
    return arr.astype(np.int32)


class LabelStore:
    """Queries and their labels for one run, in an SQLite file.

    Args:
        path: the database file.
        fingerprint: identifies the configuration that owns the store; opening a store
            written under another fingerprint raises :class:`StoreError`.
    """

    def __init__(self, path: str | Path, fingerprint: str) -> None:
        self.path = Path(path)
        self.fingerprint = fingerprint
        existed = self.path.exists()
        try:
            with self._connect() as db:
                if existed:
                    self._check_tables(db)
                db.executescript(_SCHEMA)
                columns = {r[1] for r in db.execute("PRAGMA table_info(queries)")}
                if "segments" not in columns:
                    # Stores written before per-transition segments existed: add the
                    # (nullable) column; every stored row keeps its data and meaning.
                    db.execute("ALTER TABLE queries ADD COLUMN segments BLOB")
                row = db.execute("SELECT value FROM meta WHERE key = 'fingerprint'").fetchone()
                if row is None:
                    db.execute(
                        "INSERT INTO meta (key, value) VALUES ('fingerprint', ?)", (fingerprint,)
                    )
                elif row[0] != fingerprint:
                    raise StoreError(
                        f"The label store {self.path} was written by a different configuration "
                        f"(fingerprint {row[0]}, this run's is {fingerprint}). Resume it with "
                        "its own config (`rqst run --resume RUN_DIR`) or use a new run directory."
                    )
        except sqlite3.DatabaseError as err:
            raise StoreError(
                f"{self.path} is not a readable label store ({err}). It was left untouched; "
                "restore it from a backup, or start a new run in another directory."
            ) from err

    @staticmethod
    def _check_tables(db: sqlite3.Connection) -> None:
        names = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not {"meta", "queries", "labels"} <= names:
            raise sqlite3.DatabaseError(f"missing tables (found {sorted(names)})")

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        with closing(sqlite3.connect(self.path)) as db:
            db.execute("PRAGMA synchronous = FULL")
            with db:
                yield db

    def add(self, iteration: int, slot: int, query: Query, labels: np.ndarray) -> None:
        """Commits a query and its labels in one transaction.

        Raises:
            StoreError: if (iteration, slot) is already stored (nothing is counted twice).
        """
        try:
            with self._connect() as db:
                cur = db.execute(
                    "INSERT INTO queries (iteration, slot, source, features, embeds, states,"
                    " info, segments) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        iteration,
                        slot,
                        query.source,
                        _pack(query.features),
                        _pack(query.embeds),
                        _pack(query.states),
                        json.dumps(query.info, default=float),
                        None if query.segments is None else _pack(query.segments),
                    ),
                )
                db.executemany(
                    "INSERT INTO labels (query_id, t, label) VALUES (?, ?, ?)",
                    [(cur.lastrowid, t, int(c)) for t, c in enumerate(labels)],
                )
        except sqlite3.IntegrityError as err:
            raise StoreError(
                f"Query (iteration {iteration}, slot {slot}) is already in {self.path}."
            ) from err

    def get(self, iteration: int, slot: int) -> tuple[Query, np.ndarray] | None:
        """The stored query and labels at (iteration, slot), or None."""
        with self._connect() as db:
            row = db.execute(
                "SELECT id, source, features, embeds, states, info, segments FROM queries"
                " WHERE iteration = ? AND slot = ?",
                (iteration, slot),
            ).fetchone()
            if row is None:
                return None
            labels = [
                r[0]
                for r in db.execute(
                    "SELECT label FROM labels WHERE query_id = ? ORDER BY t", (row[0],)
                )
            ]
        query = Query(
            features=_unpack(row[2]),
            embeds=_unpack(row[3]),
            states=_unpack(row[4]),
            source=row[1],
            info=json.loads(row[5]),
            segments=None if row[6] is None else _unpack(row[6]),
        )
        return query, np.asarray(labels, np.int32)

    def records(self) -> list[tuple[int, int, Query, np.ndarray]]:
        """Every stored (iteration, slot, query, labels), in the order they were written."""
        with self._connect() as db:
            rows = db.execute(
                "SELECT id, iteration, slot, source, features, embeds, states, info, segments"
                " FROM queries ORDER BY id"
            ).fetchall()
            labels: dict[int, list[int]] = {}
            for qid, label in db.execute("SELECT query_id, label FROM labels ORDER BY query_id, t"):
                labels.setdefault(qid, []).append(label)
        return [
            (
                it,
                slot,
                Query(
                    _unpack(f),
                    _unpack(e),
                    _unpack(s),
                    src,
                    json.loads(info),
                    None if seg is None else _unpack(seg),
                ),
                np.asarray(labels.get(qid, []), np.int32),
            )
            for qid, it, slot, src, f, e, s, info, seg in rows
        ]

    def labelled_set(self, max_iteration: int | None = None) -> LabelledSet:
        """All stored transitions (up to `max_iteration` inclusive) as one LabelledSet."""
        records = [
            (q, lab)
            for it, _, q, lab in self.records()
            if max_iteration is None or it <= max_iteration
        ]
        if not records:
            raise StoreError(f"{self.path} holds no labels yet.")
        data = LabelledSet.empty(records[0][0].features.shape[-1], records[0][0].embeds.shape[-1])
        for query, labels in records:
            data = data.append(query, labels)
        return data

    def count(self, min_iteration: int = 0) -> int:
        """Number of labelled transitions in iterations >= `min_iteration` (queries, not D)."""
        with self._connect() as db:
            (n,) = db.execute(
                "SELECT COUNT(*) FROM labels JOIN queries ON labels.query_id = queries.id"
                " WHERE queries.iteration >= ?",
                (min_iteration,),
            ).fetchone()
        return int(n)
