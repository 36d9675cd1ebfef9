"""`rqst sweep`: grids, their bad input, and a sweep whose runs are plain `rqst run`s."""

from __future__ import annotations

import csv
import dataclasses

import pytest

from rqst.cli import main
from rqst.configs import load_config_file
from rqst.domains.nav.run import NavRunConfig
from rqst.runner import execute
from rqst.sweep import Axis, SweepError, check_keys, parse_grid, point_name, points

TINY = [
    *("--loop.budget", "4", "--loop.eval-every", "4", "--nav.max-steps", "120"),
    *("--evaluation.n-episodes", "1", "--evaluation.no-train-env"),
    *("--evaluation.mpc.horizon", "60", "--evaluation.mpc.first.max-steps", "20"),
    *("--evaluation.mpc.replan.max-steps", "5", "--no-progress"),
]


def test_a_grid_is_lists_and_integer_ranges():
    axes = parse_grid(["method.lam=0, 0.1,inf", "loop.seed=2..4"])
    assert axes == [Axis("method.lam", ("0", "0.1", "inf")), Axis("loop.seed", ("2", "3", "4"))]
    grid = points(axes)
    assert len(grid) == 9 and grid[0] == {"method.lam": "0", "loop.seed": "2"}
    assert point_name(grid[-1]) == "laminf-seed4"
    assert point_name({"method.name": "rqst", "loop.seed": "0"}) == "rqst-seed0"


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        ([], "The grid is empty"),
        (["loop.seed"], "is not KEY=V1,V2"),
        (["loop.seed=0..x"], "a range is two integers"),
        (["loop.seed=1.5..3"], "a range is two integers"),
        (["loop.seed=3..1"], "the range 3..1 is empty"),
        (["method.lam=0,,1"], "has an empty value"),
        (["loop.seed=1", "loop.seed=2"], "given twice"),
    ],
)
def test_a_malformed_grid_names_the_problem(grid, message):
    with pytest.raises(SweepError, match=message):
        parse_grid(grid)


@pytest.mark.parametrize(
    ("key", "message"),
    [
        ("method.lamb", "method has no field 'lamb'; it has name, afs, lam"),
        ("chess.seed", "the run config has no field 'chess'"),
        ("loop", "names a group of options"),
        ("run_dir", "cannot vary"),
    ],
)
def test_an_unknown_grid_key_names_the_fields_there_are(key, message):
    with pytest.raises(SweepError, match=message):
        check_keys(NavRunConfig, [Axis(key, ("1",))])


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (["loop.seed=a"], "Error parsing --loop.seed: invalid literal for int"),
        (["method.name=nope"], "invalid choice 'nope' for argument '--method.name'"),
        (["method.lam=-1"], "λ must be >= 0"),
        (["loop.seed=x..2"], "a range is two integers"),
        (["method.lamb=1"], "Unknown grid key 'method.lamb'"),
    ],
)
def test_a_bad_value_is_a_clear_error_and_nothing_is_written(tmp_path, capsys, grid, message):
    out = tmp_path / "sweep"
    assert main(["sweep", "nav", "--grid", *grid, "--out", str(out), *TINY]) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


def test_a_sweep_runs_every_point_and_a_rerun_reuses_them(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "nav", "--grid", "loop.seed=0..1", "--out", str(out), *TINY]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "sweep: 2/2 done, 0 running, 0 failed" in err and "latest: loop.seed=1" in err
    table = (out / "results.csv").read_text()
    rows = list(csv.DictReader(table.splitlines()))
    assert {(r["loop.seed"], r["run"]) for r in rows} == {("0", "seed0"), ("1", "seed1")}
    assert {r["n_queries"] for r in rows} == {"0", "4"}
    assert (out / "sweep.log").read_text().count(" done loop.seed=") == 2
    # The same command again reuses both finished runs.
    assert main(argv) == 0
    assert (out / "results.csv").read_text() == table
    assert (out / "sweep.log").read_text().count(" done loop.seed=") == 4
    # A point's run is the plain run of its config.
    config = load_config_file(out / "runs" / "seed1" / "config.json")
    assert config.loop.seed == 1 and config.loop.budget == 4
    alone = execute(dataclasses.replace(config, run_dir=tmp_path / "alone"))
    final = {
        r["metric"]: float(r["value"])
        for r in rows
        if r["run"] == "seed1" and r["n_queries"] == "4" and r["metric"].startswith("eval/")
    }
    assert final and final == {k: alone.records[-1][k] for k in final}
