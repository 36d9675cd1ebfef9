"""The TensorBoard log of evaluation records (`--log tensorboard`; a run's whole log is
tested in test_saved_run.py, on its shared run)."""

from __future__ import annotations

import sys
from dataclasses import replace

import pytest

from rqst.runner import execute
from rqst.tblog import TensorBoardLog, TensorBoardMissingError, read_scalars
from tests.conftest import tiny_nav_config


def test_a_log_opened_on_a_run_adds_only_the_points_missing(tmp_path):
    pytest.importorskip("tensorboardX")
    log = TensorBoardLog(tmp_path)
    log.write({"n_queries": 0, "method": "rqst", "eval/a": 0.5})
    log.close()
    again = TensorBoardLog(tmp_path)  # a resumed process: replays 0, then writes 4
    again.write({"n_queries": 0, "method": "rqst", "eval/a": 0.5, "eval/b": 1.0})
    again.write({"n_queries": 4, "method": "rqst", "eval/a": 0.25, "eval/b": 2.0})
    again.close()
    expected = {"eval/a": [(0, 0.5), (4, 0.25)], "eval/b": [(0, 1.0), (4, 2.0)]}
    assert read_scalars(tmp_path) == expected


def test_without_tensorboardx_the_error_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # as if not installed
    with pytest.raises(TensorBoardMissingError, match=r"pip install rqst\[tensorboard\]"):
        TensorBoardLog(tmp_path / "tb")
    config = replace(tiny_nav_config(tmp_path / "run"), log="tensorboard")
    with pytest.raises(TensorBoardMissingError):
        execute(config)
    assert not (tmp_path / "run").exists()  # refused before anything was written
