"""The smoke world model, prepared once per test session and shared by every Car Racing
test that needs one (read it; copy it before damaging it)."""

from __future__ import annotations

import pytest

from rqst.cli import main


@pytest.fixture(scope="session")
def smoke_prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("smoke-world-model")
    assert (
        main(["carracing", "prepare", "--preset", "smoke", "--out", str(root), "--no-progress"])
        == 0
    )
    return root
