"""A durable store of queries and labels (SQLite).

Every label is committed before the loop uses it; a query and all its labels are
written in one transaction, so a killed run leaves either the whole query or none of it.
It only grows, but for a person's undo: `retract` moves the newest query's labels to the
`retracted` table (kept, and exported, never deleted) so that the query is asked again.

Comparisons (a :class:`~rqst.types.Pair` and its answer) live in a table of their own,
`comparisons`, numbered by (iteration, slot) among the same iteration's queries; an undone
one moves to `retracted_comparisons`. A store written before comparisons existed gets the
two (empty) tables when it is next opened for writing; nothing else of it changes.
"""

from __future__ import annotations

import functools
import io
import json
import sqlite3
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from rqst.errors import RqstError
from rqst.types import ABSTAIN, EQUAL, PREFER_A, PREFER_B, ComparisonSet, LabelledSet, Pair, Query

T = TypeVar("T")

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
    answered_by TEXT,
    UNIQUE (iteration, slot)
);
CREATE TABLE IF NOT EXISTS labels (
    query_id INTEGER NOT NULL REFERENCES queries(id),
    t INTEGER NOT NULL,
    label INTEGER NOT NULL,
    PRIMARY KEY (query_id, t)
);
CREATE TABLE IF NOT EXISTS retracted (
    id INTEGER PRIMARY KEY,
    iteration INTEGER NOT NULL,
    slot INTEGER NOT NULL,
    source TEXT NOT NULL,
    labels TEXT NOT NULL,
    answered_by TEXT
);
CREATE TABLE IF NOT EXISTS comparisons (
    id INTEGER PRIMARY KEY,
    iteration INTEGER NOT NULL,
    slot INTEGER NOT NULL,
    source TEXT NOT NULL,
    a BLOB NOT NULL,
    b BLOB NOT NULL,
    info TEXT NOT NULL,
    answer INTEGER NOT NULL,
    answered_by TEXT,
    UNIQUE (iteration, slot)
);
CREATE TABLE IF NOT EXISTS retracted_comparisons (
    id INTEGER PRIMARY KEY,
    iteration INTEGER NOT NULL,
    slot INTEGER NOT NULL,
    source TEXT NOT NULL,
    answer INTEGER NOT NULL,
    answered_by TEXT
);
"""
ANSWERS = (PREFER_A, PREFER_B, EQUAL, ABSTAIN)
"""The codes a stored comparison's answer may hold."""


class StoreError(RqstError, RuntimeError):
    """The label store is unreadable or belongs to another configuration."""


class InvalidLabelError(RqstError, ValueError):
    """A user's answer is not a valid label for the query."""


def _pack(x: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(x), allow_pickle=False)
    return buf.getvalue()


def _unpack(b: bytes) -> np.ndarray:
    if not isinstance(b, bytes):
        raise ValueError(f"expected an array blob, got {type(b).__name__}")
    return np.load(io.BytesIO(b), allow_pickle=False)


def _pack_side(q: Query) -> bytes:
    """One side of a pair as one blob: an .npz of its features, embeds and states."""
    buf = io.BytesIO()
    np.savez(buf, features=q.features, embeds=q.embeds, states=q.states)
    return buf.getvalue()


def _unpack_side(b: bytes, source: str) -> Query:
    if not isinstance(b, bytes):
        raise ValueError(f"expected a pair side's blob, got {type(b).__name__}")
    with np.load(io.BytesIO(b), allow_pickle=False) as z:
        return Query(z["features"], z["embeds"], z["states"], source)


def validate_answer(answer: Any) -> int:
    """Checks a comparison's answer: PREFER_A (0), PREFER_B (1), EQUAL (2) or ABSTAIN (-1).

    Raises:
        InvalidLabelError: naming what was given and what is accepted.
    """
    if isinstance(answer, bool) or not isinstance(answer, (int, np.integer)):
        raise InvalidLabelError(
            f"A comparison's answer is an integer ({PREFER_A} A, {PREFER_B} B, {EQUAL} "
            f"equal, {ABSTAIN} can't tell), got {answer!r}."
        )
    if int(answer) not in ANSWERS:
        raise InvalidLabelError(
            f"A comparison's answer is {PREFER_A} (A), {PREFER_B} (B), {EQUAL} (equal) or "
            f"{ABSTAIN} (can't tell); got {int(answer)}."
        )
    return int(answer)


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


KEEP = "It was left untouched; restore it from a backup, or start a new run in another directory."


def _reading(method: Callable[..., T]) -> Callable[..., T]:
    """Turns a raw sqlite/numpy/JSON failure while a store method reads into a StoreError."""

    @functools.wraps(method)
    def read(self: LabelStore, *args: Any, **kwargs: Any) -> T:
        try:
            return method(self, *args, **kwargs)
        except StoreError:
            raise
        except (sqlite3.DatabaseError, ValueError, OSError, EOFError) as err:
            raise StoreError(f"{self.path} could not be read ({err}). {KEEP}") from err

    return read


class LabelStore:
    """Queries and their labels for one run, in an SQLite file.

    A missing or 0-byte file (a kill between creating the file and writing its schema) is
    a new store. Anything else that is not this run's store raises :class:`StoreError`
    naming the file and the fix, and leaves the file as it was.

    Args:
        path: the database file.
        fingerprint: identifies the configuration that owns the store; opening a store
            written under another fingerprint raises :class:`StoreError`.
        read_only: only read (for plotting): never create, migrate or write.
    """

    def __init__(self, path: str | Path, fingerprint: str, *, read_only: bool = False) -> None:
        self.path = Path(path)
        self.fingerprint = fingerprint
        self.read_only = read_only
        fresh = not self.path.exists() or self.path.stat().st_size == 0
        if fresh and read_only:
            raise StoreError(f"{self.path} holds no label store yet.")
        try:
            with self._connect() as db:
                if fresh:
                    db.executescript(_SCHEMA)
                else:
                    self._check_tables(db)
                    if not read_only:
                        self._migrate(db)
                row = db.execute("SELECT value FROM meta WHERE key = 'fingerprint'").fetchone()
                if row is None:
                    (n_queries,) = db.execute("SELECT COUNT(*) FROM queries").fetchone()
                    if n_queries or read_only:
                        raise StoreError(
                            f"The label store {self.path} holds {n_queries} queries but no "
                            f"fingerprint, so which run it belongs to is unknown. {KEEP}"
                        )
                    # Killed after the schema but before the fingerprint: still a new store.
                    db.execute(
                        "INSERT INTO meta (key, value) VALUES ('fingerprint', ?)", (fingerprint,)
                    )
                elif row[0] != fingerprint:
                    raise StoreError(
                        f"The label store {self.path} was written by a different configuration "
                        f"(fingerprint {row[0]}, this run's is {fingerprint}): it was copied "
                        "from another run, or written by a version of rqst that fingerprints "
                        "configs differently. It was left untouched, every label in it "
                        "intact; start this run in a new run directory."
                    )
        except sqlite3.DatabaseError as err:
            raise StoreError(f"{self.path} is not a readable label store ({err}). {KEEP}") from err

    @staticmethod
    def _migrate(db: sqlite3.Connection) -> None:
        columns = {r[1] for r in db.execute("PRAGMA table_info(queries)")}
        if "segments" not in columns:
            # Stores written before per-transition segments existed: add the (nullable)
            # column; every stored row keeps its data and meaning.
            db.execute("ALTER TABLE queries ADD COLUMN segments BLOB")
        if "answered_by" not in columns:
            # Stores written before the answerer was recorded: theirs stays unknown (NULL).
            db.execute("ALTER TABLE queries ADD COLUMN answered_by TEXT")
        db.executescript(_SCHEMA)  # tables added since (IF NOT EXISTS): `retracted`

    @staticmethod
    def _check_tables(db: sqlite3.Connection) -> None:
        names = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not {"meta", "queries", "labels"} <= names:
            raise sqlite3.DatabaseError(f"missing tables (found {sorted(names)})")

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        if self.read_only:
            conn = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True)
        else:
            conn = sqlite3.connect(self.path)
        with closing(conn) as db:
            if not self.read_only:
                db.execute("PRAGMA synchronous = FULL")
            with db:
                yield db

    def _bad(self, where: str, problem: str) -> StoreError:
        return StoreError(f"The label store {self.path} is damaged: {where} {problem}. {KEEP}")

    @_reading
    def verify(self, n_classes: int) -> None:
        """Checks every stored query before a run uses them.

        Each query must decode, have one label per transition (t = 0..T-1), each a class
        index in 0..n_classes-1 or ABSTAIN; iterations must run without gaps and every
        iteration but the last must hold as many queries as the others (a row deleted
        from the middle would otherwise be asked again and shift the replay).

        Raises:
            StoreError: naming the file, the query and the problem. Nothing is modified.
        """
        with self._connect() as db:
            rows = db.execute(
                "SELECT id, iteration, slot, features, segments FROM queries ORDER BY id"
            ).fetchall()
            labels: dict[int, list[tuple[int, int]]] = {}
            for qid, t, label in db.execute("SELECT query_id, t, label FROM labels"):
                labels.setdefault(qid, []).append((t, label))
        ids = {r[0] for r in rows}
        orphans = sorted(set(labels) - ids)
        if orphans:
            raise self._bad(
                "labels", f"refer to {len(orphans)} missing queries (ids {orphans[:5]})"
            )
        slots: dict[int, list[int]] = {}
        for iteration, slot, answer, a, b in self._comparison_rows():
            where = f"the comparison at iteration {iteration}, slot {slot}"
            if answer not in ANSWERS:
                raise self._bad(where, f"holds answer {answer}, not one of {list(ANSWERS)}")
            try:
                side_a, side_b = _unpack_side(a, ""), _unpack_side(b, "")
            except (ValueError, OSError, EOFError, KeyError) as err:
                raise self._bad(where, f"does not decode ({err})") from None
            if side_a.features.shape != side_b.features.shape:
                raise self._bad(where, "has sides of different shapes")
            slots.setdefault(iteration, []).append(slot)
        for qid, iteration, slot, features, segments in rows:
            where = f"the query at iteration {iteration}, slot {slot}"
            try:
                length = int(_unpack(features).shape[0])
                if segments is not None and _unpack(segments).shape != (length,):
                    raise ValueError("segments do not match the transitions")
            except (ValueError, OSError, EOFError) as err:
                raise self._bad(where, f"does not decode ({err})") from None
            got = sorted(labels.get(qid, []))
            if [t for t, _ in got] != list(range(length)):
                raise self._bad(
                    where, f"has labels for transitions {[t for t, _ in got][:10]} of {length}"
                )
            bad = [c for _, c in got if not ABSTAIN <= c < n_classes]
            if bad:
                raise self._bad(
                    where,
                    f"holds label(s) {bad[:5]} outside 0..{n_classes - 1} (or {ABSTAIN}, abstain)",
                )
            slots.setdefault(iteration, []).append(slot)
        iterations = sorted(slots)
        for it in iterations:
            if sorted(slots[it]) != list(range(len(slots[it]))):
                raise self._bad(f"iteration {it}", f"has query slots {sorted(slots[it])}")
        loop_its = [it for it in iterations if it >= 0]
        if loop_its and loop_its != list(range(len(loop_its))):
            missing = sorted(set(range(loop_its[-1] + 1)) - set(loop_its))
            raise self._bad("iterations", f"{missing[:5]} are missing")
        full = {len(slots[it]) for it in loop_its[:-1]}
        if len(full) > 1 or (full and len(slots[loop_its[-1]]) > max(full)):
            counts = {it: len(slots[it]) for it in loop_its}
            raise self._bad("iterations", f"hold unequal numbers of queries ({counts})")

    def _has_table(self, db: sqlite3.Connection, name: str) -> bool:
        return (
            db.execute(
                "SELECT 1 FROM sqlite_master WHERE type='table' AND name = ?", (name,)
            ).fetchone()
            is not None
        )

    def _comparison_rows(self) -> list[tuple[Any, ...]]:
        """(iteration, slot, answer, a, b) of every stored comparison, oldest first."""
        with self._connect() as db:
            if not self._has_table(db, "comparisons"):  # an older store, opened read-only
                return []
            return db.execute(
                "SELECT iteration, slot, answer, a, b FROM comparisons ORDER BY id"
            ).fetchall()

    def _slot_taken(self, db: sqlite3.Connection, iteration: int, slot: int) -> bool:
        for table in ("queries", "comparisons"):
            if (
                self._has_table(db, table)
                and db.execute(
                    f"SELECT 1 FROM {table} WHERE iteration = ? AND slot = ?", (iteration, slot)
                ).fetchone()
            ):
                return True
        return False

    def add_comparison(
        self, iteration: int, slot: int, pair: Pair, answer: int, *, answered_by: str | None = None
    ) -> None:
        """Commits a pair and its answer in one transaction.

        Raises:
            StoreError: (iteration, slot) is already stored, as a query or a comparison.
            InvalidLabelError: the answer is none of the comparison answers.
        """
        answer = validate_answer(answer)
        if self.read_only:
            raise StoreError(f"{self.path} was opened read-only; nothing was written.")
        with self._connect() as db:
            if self._slot_taken(db, iteration, slot):
                raise StoreError(
                    f"Query (iteration {iteration}, slot {slot}) is already in {self.path}."
                )
            db.execute(
                "INSERT INTO comparisons (iteration, slot, source, a, b, info, answer,"
                " answered_by) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    iteration,
                    slot,
                    pair.source,
                    _pack_side(pair.a),
                    _pack_side(pair.b),
                    json.dumps(pair.info, default=float),
                    answer,
                    answered_by,
                ),
            )

    @_reading
    def get_comparison(self, iteration: int, slot: int) -> tuple[Pair, int] | None:
        """The stored pair and answer at (iteration, slot), or None."""
        with self._connect() as db:
            if not self._has_table(db, "comparisons"):
                return None
            row = db.execute(
                "SELECT source, a, b, info, answer FROM comparisons"
                " WHERE iteration = ? AND slot = ?",
                (iteration, slot),
            ).fetchone()
        if row is None:
            return None
        src, a, b, info, answer = row
        pair = Pair(_unpack_side(a, src), _unpack_side(b, src), src, json.loads(info))
        return pair, int(answer)

    @_reading
    def comparison_records(self) -> list[tuple[int, int, Pair, int, str | None]]:
        """Every stored (iteration, slot, pair, answer, answered_by), oldest first."""
        with self._connect() as db:
            if not self._has_table(db, "comparisons"):
                return []
            rows = db.execute(
                "SELECT iteration, slot, source, a, b, info, answer, answered_by FROM comparisons"
                " ORDER BY id"
            ).fetchall()
        return [
            (it, slot, Pair(_unpack_side(a, src), _unpack_side(b, src), src, json.loads(info)),
             int(ans), who)
            for it, slot, src, a, b, info, ans, who in rows
        ]  # fmt: skip

    @_reading
    def retracted_comparisons(self) -> list[tuple[int, int, str, int, str | None]]:
        """Every undone comparison, oldest first: (iteration, slot, source, answer, answered_by)."""
        with self._connect() as db:
            if not self._has_table(db, "retracted_comparisons"):
                return []
            return [
                (it, slot, src, int(ans), who)
                for it, slot, src, ans, who in db.execute(
                    "SELECT iteration, slot, source, answer, answered_by FROM"
                    " retracted_comparisons ORDER BY id"
                )
            ]

    def comparison_set(self, steps: int, feature_dim: int, embed_dim: int) -> ComparisonSet:
        """Every stored comparison as one ComparisonSet (empty if there are none)."""
        pairs = ComparisonSet.empty(steps, feature_dim, embed_dim)
        for _, _, pair, answer, _ in self.comparison_records():
            pairs = pairs.append(pair, answer)
        return pairs

    def add(
        self,
        iteration: int,
        slot: int,
        query: Query,
        labels: np.ndarray,
        *,
        answered_by: str | None = None,
    ) -> None:
        """Commits a query and its labels in one transaction.

        Args:
            answered_by: who gave the labels (`simulated`, `terminal`, `web`, ...).

        Raises:
            StoreError: if (iteration, slot) is already stored (nothing is counted twice).
        """
        if self.read_only:
            raise StoreError(f"{self.path} was opened read-only; nothing was written.")
        try:
            with self._connect() as db:
                if (
                    self._has_table(db, "comparisons")
                    and db.execute(
                        "SELECT 1 FROM comparisons WHERE iteration = ? AND slot = ?",
                        (iteration, slot),
                    ).fetchone()
                ):
                    raise sqlite3.IntegrityError("the slot holds a comparison")
                cur = db.execute(
                    "INSERT INTO queries (iteration, slot, source, features, embeds, states,"
                    " info, segments, answered_by) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        iteration,
                        slot,
                        query.source,
                        _pack(query.features),
                        _pack(query.embeds),
                        _pack(query.states),
                        json.dumps(query.info, default=float),
                        None if query.segments is None else _pack(query.segments),
                        answered_by,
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

    def retract(self, iteration: int, slot: int) -> np.ndarray:
        """Undoes the newest query's labels, so the loop asks it again: in one transaction
        the query and its labels leave `queries` / `labels` and its labels (with who gave
        them) go to `retracted`, where they stay.

        Returns:
            The retracted labels.

        Raises:
            StoreError: if (iteration, slot) is not the newest query stored.
        """
        if self.read_only:
            raise StoreError(f"{self.path} was opened read-only; nothing was written.")
        with self._connect() as db:
            row = db.execute(
                "SELECT id, iteration, slot, source, answered_by FROM queries"
                " ORDER BY id DESC LIMIT 1"
            ).fetchone()
            pair = None
            if self._has_table(db, "comparisons"):
                pair = db.execute(
                    "SELECT id, iteration, slot, source, answered_by, answer FROM comparisons"
                    " ORDER BY id DESC LIMIT 1"
                ).fetchone()
            if pair is not None and (row is None or (pair[1], pair[2]) > (row[1], row[2])):
                if (pair[1], pair[2]) != (iteration, slot) or iteration < 0:
                    raise StoreError(
                        f"Only the newest answer can be undone; (iteration {iteration}, slot "
                        f"{slot}) is not it (newest: {(pair[1], pair[2])}). Nothing was changed."
                    )
                db.execute(
                    "INSERT INTO retracted_comparisons (iteration, slot, source, answer,"
                    " answered_by) VALUES (?, ?, ?, ?, ?)",
                    (iteration, slot, pair[3], pair[5], pair[4]),
                )
                db.execute("DELETE FROM comparisons WHERE id = ?", (pair[0],))
                return np.asarray([pair[5]], np.int32)
            if row is None or (row[1], row[2]) != (iteration, slot) or iteration < 0:
                newest = None if row is None else (row[1], row[2])
                raise StoreError(
                    f"Only the newest query's labels can be undone; (iteration {iteration}, "
                    f"slot {slot}) is not it (newest: {newest}). Nothing was changed."
                )
            labels = [
                r[0]
                for r in db.execute(
                    "SELECT label FROM labels WHERE query_id = ? ORDER BY t", (row[0],)
                )
            ]
            db.execute(
                "INSERT INTO retracted (iteration, slot, source, labels, answered_by)"
                " VALUES (?, ?, ?, ?, ?)",
                (iteration, slot, row[3], json.dumps(labels), row[4]),
            )
            db.execute("DELETE FROM labels WHERE query_id = ?", (row[0],))
            db.execute("DELETE FROM queries WHERE id = ?", (row[0],))
        return np.asarray(labels, np.int32)

    @_reading
    def retracted(self) -> list[tuple[int, int, str, np.ndarray, str | None]]:
        """Every undone answer, oldest first: (iteration, slot, source, labels, answered_by)."""
        with self._connect() as db:
            names = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if "retracted" not in names:  # an older store, opened read-only
                return []
            rows = db.execute(
                "SELECT iteration, slot, source, labels, answered_by FROM retracted ORDER BY id"
            ).fetchall()
        return [
            (it, slot, src, np.asarray(json.loads(labels), np.int32), who)
            for it, slot, src, labels, who in rows
        ]

    @_reading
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

    @_reading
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

    @_reading
    def answerers(self) -> dict[tuple[int, int], str | None]:
        """Who answered each stored (iteration, slot); None where it was not recorded."""
        with self._connect() as db:
            columns = {r[1] for r in db.execute("PRAGMA table_info(queries)")}
            if "answered_by" not in columns:  # an older store, opened read-only
                return {}
            rows = db.execute("SELECT iteration, slot, answered_by FROM queries").fetchall()
        return {(it, slot): who for it, slot, who in rows}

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

    @_reading
    def count(self, min_iteration: int = 0) -> int:
        """Answers in iterations >= `min_iteration` (queries, not D): labelled transitions,
        and one per comparison."""
        with self._connect() as db:
            (n,) = db.execute(
                "SELECT COUNT(*) FROM labels JOIN queries ON labels.query_id = queries.id"
                " WHERE queries.iteration >= ?",
                (min_iteration,),
            ).fetchone()
            if self._has_table(db, "comparisons"):
                (k,) = db.execute(
                    "SELECT COUNT(*) FROM comparisons WHERE iteration >= ?", (min_iteration,)
                ).fetchone()
                n += k
        return int(n)
