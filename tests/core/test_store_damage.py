"""A damaged run directory is a clear error that names the file and the fix, never a raw
sqlite3/numpy/JAX error, and nothing in it is modified."""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from tests.conftest import tiny_nav_config

from rqst.cli import main
from rqst.runner import execute


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    config = tiny_nav_config(tmp_path_factory.mktemp("finished") / "run")
    execute(config)
    return config.run_dir


@pytest.fixture
def run_dir(finished, tmp_path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(finished, copy)
    return copy


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


def _sql(run_dir: Path, *statements: str, params=()) -> None:
    with sqlite3.connect(run_dir / "labels.sqlite") as db:
        for stmt in statements:
            db.execute(stmt, params)
    db.close()


def _query_id(run_dir: Path, iteration: int, slot: int) -> int:
    with sqlite3.connect(run_dir / "labels.sqlite") as db:
        (qid,) = db.execute(
            "SELECT id FROM queries WHERE iteration = ? AND slot = ?", (iteration, slot)
        ).fetchone()
    db.close()
    return qid


DAMAGE = {
    "a missing label row": (
        lambda d: _sql(d, f"DELETE FROM labels WHERE query_id = {_query_id(d, 1, 0)}"),
        r"iteration 1, slot 0 has labels for transitions \[\] of 1",
    ),
    "a missing query row": (
        lambda d: _sql(
            d,
            f"DELETE FROM labels WHERE query_id = {_query_id(d, 0, 2)}",
            f"DELETE FROM queries WHERE id = {_query_id(d, 0, 2)}",
        ),
        r"iteration 0 has query slots \[0, 1, 3\]",
    ),
    "a missing iteration": (
        lambda d: _sql(
            d,
            "DELETE FROM labels WHERE query_id IN (SELECT id FROM queries WHERE iteration = 0)",
            "DELETE FROM queries WHERE iteration = 0",
        ),
        r"iterations \[0\] are missing",
    ),
    "a label out of range": (
        lambda d: _sql(d, f"UPDATE labels SET label = 7 WHERE query_id = {_query_id(d, 1, 3)}"),
        r"iteration 1, slot 3 holds label\(s\) \[7\] outside 0\.\.2",
    ),
    "a changed fingerprint": (
        lambda d: _sql(d, "UPDATE meta SET value = 'abc' WHERE key = 'fingerprint'"),
        r"written by a different configuration \(fingerprint abc",
    ),
    "a lost fingerprint": (
        lambda d: _sql(d, "DELETE FROM meta"),
        "holds 9 queries but no fingerprint",
    ),
    "an undecodable array": (
        lambda d: _sql(
            d, "UPDATE queries SET features = ? WHERE iteration = 1 AND slot = 1", params=(b"x",)
        ),
        "iteration 1, slot 1 does not decode",
    ),
    "a partly written metrics line": (
        lambda d: (d / "metrics.jsonl").write_bytes((d / "metrics.jsonl").read_bytes()[:-40]),
        r"Line 3 of .*metrics\.jsonl is incomplete.*Delete that line",
    ),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_run_directory_is_a_clear_error(run_dir, capsys, damage):
    spoil, message = DAMAGE[damage]
    spoil(run_dir)
    before = _snapshot(run_dir)
    assert main(["run", "--resume", str(run_dir)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("rqst: error: ")
    assert re.search(message, err), err
    name = "metrics.jsonl" if "metrics" in damage else "labels.sqlite"
    assert str(run_dir / name) in err
    assert "Traceback" not in err
    assert _snapshot(run_dir) == before


def test_a_zero_byte_store_is_a_new_store(finished, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copy(finished / "config.json", run_dir / "config.json")
    (run_dir / "labels.sqlite").write_bytes(b"")  # killed between creation and schema
    assert main(["run", "--resume", str(run_dir)]) == 0
    assert _strip(run_dir) == _strip(finished)


def _strip(run_dir: Path) -> list[dict]:
    return [
        {k: v for k, v in json.loads(line).items() if not k.startswith("time/")}
        for line in (run_dir / "metrics.jsonl").read_text().splitlines()
    ]


def test_read_only_store_never_writes(finished):
    from rqst.configs import fingerprint, load_config_file
    from rqst.store import LabelStore, StoreError
    from rqst.types import Query

    path = finished / "labels.sqlite"
    before = path.read_bytes()
    store = LabelStore(
        path, fingerprint(load_config_file(finished / "config.json")), read_only=True
    )
    assert store.count() == 8
    x = np.zeros((1, 2), np.float32)
    with pytest.raises(StoreError, match="read-only"):
        store.add(9, 0, Query(x, x, np.zeros((2, 2), np.float32), "u"), np.array([1]))
    assert path.read_bytes() == before
