"""The `rqst` command: dispatch, errors that name the fix, and the experiment entry point."""

from __future__ import annotations

import csv
import json

import pytest

from rqst.cli import main
from rqst.experiments.run import run_experiment


def test_help_lists_commands_domains_and_experiments(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for word in ("run", "experiment", "plot", "demo", "nav", "nav-q1", "nav-q6"):
        assert word in out


def test_unknown_command_and_domain(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err
    assert main(["run", "chess"]) == 2
    assert "expected a domain (" in capsys.readouterr().err


def test_unknown_method_is_rejected_with_the_choices(capsys):
    with pytest.raises(SystemExit) as err:
        main(["run", "nav", "--method.name", "bogus"])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "bogus" in message and "mpc-rollout" in message


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--method.lam", "-1"], "λ must be >= 0"),
        (["--method.afs", "u", "zz"], "Unknown acquisition function 'zz'"),
        (["--method.afs"], "at least one acquisition function"),
        (["--nav.trap-center", "0.35", "0.3"], "overlaps"),
        (["--loop.ensemble.activation", "gelu"], "gelu"),
    ],
)
def test_bad_values_are_errors_not_tracebacks(tmp_path, capsys, flags, message):
    run_dir = tmp_path / "r"
    with pytest.raises(SystemExit) as err:
        main(["run", "nav", "--run-dir", str(run_dir), *flags])
    assert err.value.code == 2
    assert message in capsys.readouterr().err
    assert not run_dir.exists()


@pytest.fixture(scope="module")
def q5(nav_q5):
    out, base, summary, _ = nav_q5
    return out, base, summary


def test_experiment_writes_results_summary_and_figure(q5, tmp_path, capsys):
    out, _, summary = q5
    assert (out / "nav-q5.png").stat().st_size > 10_000
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"λ=0", "λ=∞"}
    assert {r["seed"] for r in rows} == {"0", "1"}
    saved = json.loads((out / "summary.json").read_text())
    stat = saved["methods"]["λ=0"]["metrics"]["eval/test_success"]
    assert stat["n_seeds"] == 2 and 0.0 <= stat["mean"] <= 1.0 and stat["stderr"] >= 0.0
    assert summary["methods"].keys() == saved["methods"].keys()
    # Redrawing reads the files only, and a run directory gets its own figure.
    (out / "nav-q5.png").unlink()
    assert main(["plot", str(out), str(out / "runs" / "rqst-u-pos-neg-n-lam0" / "seed0")]) == 0
    assert (out / "nav-q5.png").exists()
    assert (out / "runs" / "rqst-u-pos-neg-n-lam0" / "seed0" / "metrics.png").exists()
    assert main(["plot", str(tmp_path)]) == 2
    assert "neither results.csv" in capsys.readouterr().err


def test_unknown_experiment_lists_the_names():
    with pytest.raises(ValueError, match=r"Unknown experiment 'nav-q9'; choose one of \["):
        run_experiment("nav-q9")


def test_bad_mnist_data_is_an_error_that_leaves_no_run_directory(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    run_dir = tmp_path / "r"
    assert main(["run", "mnist", "--data", str(empty), "--run-dir", str(run_dir)]) == 1
    assert "missing MNIST file train-images-idx3-ubyte" in capsys.readouterr().err
    assert not run_dir.exists()


def test_experiment_never_reuses_a_finished_run_of_another_config(q5):
    from dataclasses import replace

    from rqst.experiments.run import ExperimentError

    out, base, _ = q5
    again = run_experiment("nav-q5", seeds=2, out=out, workers=1, base=base)
    assert again["methods"]["λ=0"]["n_queries"] == 8  # finished runs reused as they are
    changed = replace(base, nav=replace(base.nav, max_steps=140))
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ExperimentError, match=r"nav\.max_steps: 150 → 140.*a new --out.*--runs"):
        run_experiment("nav-q5", seeds=2, out=out, workers=1, base=changed)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # A different budget says the same, before any run starts.
    with pytest.raises(ExperimentError, match=r"loop\.budget: 8 → 4"):
        run_experiment("nav-q5", seeds=2, out=out, workers=1, base=base, budget=4)
