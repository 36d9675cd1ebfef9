"""The label store: refuses what is not its own and leaves it untouched, migrates old
schemas, keeps one answer per query, moves only the newest aside on undo, and checks
labels before storing them."""

from __future__ import annotations

import io
import sqlite3

import numpy as np
import pytest

from rqst.store import InvalidLabelError, LabelStore, StoreError, validate_labels
from rqst.types import Query

FP = "test-fingerprint"


def test_corrupt_store_is_refused_and_left_untouched(tmp_path):
    path = tmp_path / "labels.db"
    content = np.random.default_rng(0).bytes(8192)
    path.write_bytes(content)
    with pytest.raises(StoreError, match="not a readable label store"):
        LabelStore(path, FP)
    assert path.read_bytes() == content


def test_foreign_sqlite_file_is_refused_and_left_untouched(tmp_path):
    path = tmp_path / "other.db"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE notes (x TEXT)")
    db.close()
    content = path.read_bytes()
    with pytest.raises(StoreError, match="not a readable label store"):
        LabelStore(path, FP)
    assert path.read_bytes() == content


def test_fingerprint_mismatch_is_refused(tmp_path):
    LabelStore(tmp_path / "labels.db", "config-a")
    LabelStore(tmp_path / "labels.db", "config-a")  # same fingerprint reopens fine
    with pytest.raises(StoreError, match="different configuration"):
        LabelStore(tmp_path / "labels.db", "config-b")


# The store schema before the `segments` column was added (commit 75a09e7 and earlier).
_SCHEMA_WITHOUT_SEGMENTS = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE queries (
    id INTEGER PRIMARY KEY, iteration INTEGER NOT NULL, slot INTEGER NOT NULL,
    source TEXT NOT NULL, features BLOB NOT NULL, embeds BLOB NOT NULL,
    states BLOB NOT NULL, info TEXT NOT NULL, UNIQUE (iteration, slot)
);
CREATE TABLE labels (
    query_id INTEGER NOT NULL REFERENCES queries(id), t INTEGER NOT NULL,
    label INTEGER NOT NULL, PRIMARY KEY (query_id, t)
);
"""


def test_store_from_before_segments_column_is_migrated(tmp_path):
    path = tmp_path / "labels.db"
    x = np.full((1, 2), 0.5, np.float32)
    blob = io.BytesIO()
    np.save(blob, x)
    with sqlite3.connect(path) as db:
        db.executescript(_SCHEMA_WITHOUT_SEGMENTS)
        db.execute("INSERT INTO meta VALUES ('fingerprint', ?)", (FP,))
        db.execute(
            "INSERT INTO queries VALUES (1, 0, 0, 'u', ?, ?, ?, '{}')",
            (blob.getvalue(), blob.getvalue(), blob.getvalue()),
        )
        db.execute("INSERT INTO labels VALUES (1, 0, 2)")
    db.close()
    got = LabelStore(path, FP).get(0, 0)
    assert got is not None  # migrated: the old query reads back unchanged
    np.testing.assert_array_equal(got[0].features, x)
    np.testing.assert_array_equal(got[1], [2])
    assert got[0].segments is None
    with sqlite3.connect(path) as db:
        columns = {r[1] for r in db.execute("PRAGMA table_info(queries)")}
        (n_labels,) = db.execute("SELECT COUNT(*) FROM labels").fetchone()
    db.close()
    assert "segments" in columns and n_labels == 1


def query(t: int = 1) -> Query:
    x = np.full((t, 2), 0.5, np.float32)
    return Query(features=x, embeds=x, states=np.zeros((t + 1, 2), np.float32), source="u")


def test_store_roundtrip_and_no_duplicates(tmp_path):
    store = LabelStore(tmp_path / "labels.db", FP)
    store.add(0, 0, query(2), np.array([1, -1]))
    with pytest.raises(StoreError, match="already in"):
        store.add(0, 0, query(2), np.array([2, 2]))
    got = LabelStore(tmp_path / "labels.db", FP).get(0, 0)
    assert got is not None
    np.testing.assert_array_equal(got[1], [1, -1])
    np.testing.assert_array_equal(got[0].features, query(2).features)
    assert store.count() == 2
    assert store.labelled_set().n_labelled == 1  # the abstention is stored, not a label


@pytest.mark.parametrize(
    ("labels", "match"),
    [
        ([7], "class indices 0..2"),
        ([-2], "class indices 0..2"),
        ([1, 1], "Expected 1 labels"),
        (1, "Expected 1 labels"),
        ([1.5], "integers"),
        ([float("nan")], "integers"),
    ],
)
def test_validate_labels_rejects(labels, match):
    with pytest.raises(InvalidLabelError, match=match):
        validate_labels(query(1), labels, 3)


def test_validate_labels_accepts():
    np.testing.assert_array_equal(validate_labels(query(3), [0, -1, 2.0], 3), [0, -1, 2])


def test_retract_moves_only_the_newest_answer_aside(tmp_path):
    store = LabelStore(tmp_path / "labels.db", FP)
    store.add(0, 0, query(), np.array([2]), answered_by="web")
    store.add(0, 1, query(), np.array([0]), answered_by="web")
    with pytest.raises(StoreError, match="Only the newest query's labels can be undone"):
        store.retract(0, 0)
    assert store.count() == 2 and store.retracted() == []
    assert store.retract(0, 1).tolist() == [0]
    assert store.get(0, 1) is None and store.count() == 1
    ((it, slot, source, labels, who),) = store.retracted()
    assert (it, slot, source, labels.tolist(), who) == (0, 1, "u", [0], "web")
    store.verify(3)  # what is left is a whole store
    store.add(0, 1, query(), np.array([1]), answered_by="web")  # asked again
    assert store.get(0, 1)[1].tolist() == [1] and len(store.retracted()) == 1
