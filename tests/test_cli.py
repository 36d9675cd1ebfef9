"""The `rqst` command: dispatch, errors that name the fix, and the experiment entry point."""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass

import pytest
import tyro

from rqst.cli import main
from rqst.domains.mnist.config import MNIST_BASELINES
from rqst.domains.nav.config import NAV_BASELINES
from rqst.experiments.run import run_experiment
from rqst.experiments.tables import print_curves
from rqst.loop import MethodConfig, method_choices
from rqst.plotting import draw_experiment
from rqst.registry import BUILTIN_COMMANDS, Command, domain_commands
from tests.conftest import install_entry_points, texts


def test_help_lists_commands_domains_and_experiments(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for word in ("run", "experiment", "plot", "demo", "labels", "vae", "carracing", "nav"):
        assert word in out
    assert main(["experiment", "--help"]) == 0
    out = capsys.readouterr().out
    assert "nav-q1" in out and "nav-q6" in out and "mnist-q1" in out


def test_unknown_command_and_domain(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err
    assert main(["run", "chess"]) == 2
    assert "expected a domain (" in capsys.readouterr().err
    assert main(["sweep", "chess", "--out", "x"]) == 2
    assert "unknown domain 'chess'" in capsys.readouterr().err


HELLO = Command("[NAME]", "say hello", lambda argv: print("hello", *argv) or 0)
"""A package's command, as the `rqst.commands` entry-point group names it."""


def test_a_package_adds_a_command_and_one_that_fails_to_load_says_why(
    tmp_path, monkeypatch, capsys
):
    install_entry_points(
        tmp_path / "site",
        monkeypatch,
        "rqst-hello",
        "[rqst.commands]\nhello = tests.test_cli:HELLO\nbroken = rqst_nowhere:COMMAND\n"
        "vae = tests.test_cli:HELLO\n",  # rqst's own names win
    )
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "hello [NAME]" in out and "say hello" in out
    assert "broken" in out and "fails to load" in out
    assert main(["hello", "you"]) == 0
    assert capsys.readouterr().out == "hello you\n"
    assert main(["broken"]) == 1
    assert "Command 'broken' (entry point 'broken' = 'rqst_nowhere:COMMAND' of package" in (
        capsys.readouterr().err
    )
    assert domain_commands()["vae"] is BUILTIN_COMMANDS["vae"]


def test_a_command_missing_what_it_works_on_says_so(capsys):
    assert main(["plot"]) == 2
    assert "at least one DIR" in capsys.readouterr().err
    for argv in (["run", "--resume"], ["run", "--resume", "--user", "web"]):
        assert main(argv) == 2
        assert "name the run directory first" in capsys.readouterr().err
    for argv in (["labels"], ["labels", "export"], ["sweep", "nav", "--grid", "loop.seed=0"]):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2
        err = " ".join(capsys.readouterr().err.replace("│", " ").split())
        assert "Missing" in err or "required" in err, (argv, err)


def test_unknown_method_is_rejected_with_the_choices(capsys):
    with pytest.raises(SystemExit) as err:
        main(["run", "nav", "--method.name", "bogus"])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "bogus" in message and "mpc-rollout" in message


def option_help(out: str, option: str) -> str:
    """The help text of one option in tyro's `--help` box, joined into one line."""
    lines = [line.strip(" │") for line in out.splitlines()]
    start = next(i for i, line in enumerate(lines) if line.startswith(f"{option} "))
    text = []
    for line in lines[start + 1 :]:
        if line.startswith("-") or not line or line.startswith("╰"):
            break
        text.append(line)
    return " ".join(text)


OneBaseline = method_choices(("only-this",))


@dataclass(frozen=True)
class OneBaselineMethod(MethodConfig):
    name: OneBaseline = "rqst"  # type: ignore[valid-type]


@pytest.mark.parametrize(
    ("domain", "baselines"), [("nav", NAV_BASELINES), ("mnist", MNIST_BASELINES)]
)
def test_a_domains_method_help_names_exactly_its_methods(domain, baselines, monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "80")  # one column of options
    with pytest.raises(SystemExit):
        main(["run", domain, "--help"])
    text = option_help(capsys.readouterr().out, "--method.name")
    assert set(re.findall(r"`([a-z-]+)`", text)) == {"rqst", *baselines}, text
    # A method config that narrows the choices and writes no help of its own.
    with pytest.raises(SystemExit):
        tyro.cli(OneBaselineMethod, args=["--help"])
    text = option_help(capsys.readouterr().out, "--name")
    assert text.startswith("`rqst` (synthesised queries) or the baseline `only-this`."), text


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


def test_experiment_writes_results_summary_and_figure(q5, tmp_path, capsys, saved_figures):
    out, _, summary = q5
    assert (out / "nav-q5.png").exists()
    draw_experiment(out)  # what the figure shows, redrawn from the files alone
    shown = texts(saved_figures["nav-q5.png"])
    assert shown[0].startswith("nav-q5: Q5: λ, realistic vs informative queries")
    for name in ("test-env success rate", "final test-env success rate", "unsafe recall"):
        assert name in shown, shown
    assert {"λ=0", "λ=∞"} <= set(shown)  # both methods, in the legend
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


def test_labels_export_says_which_answers_are_the_initial_data(tmp_path, capsys):
    import numpy as np

    from rqst.configs import config_to_dict, fingerprint
    from rqst.store import LabelStore
    from rqst.types import Query
    from tests.conftest import tiny_nav_config

    config = tiny_nav_config(tmp_path / "run")
    config.run_dir.mkdir()
    (config.run_dir / "config.json").write_text(json.dumps(config_to_dict(config)))
    store = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config))

    def query(n: int, source: str) -> Query:
        x = np.full((n, 2), 0.5, np.float32)
        return Query(features=x, embeds=x, states=np.zeros((n + 1, 2), np.float32), source=source)

    store.add(-1, 0, query(3, "demo"), np.array([0, 1, 2]), answered_by="simulated")
    store.add(0, 0, query(1, "u"), np.array([1]), answered_by="web")
    store.add(0, 1, query(1, "pos"), np.array([2]), answered_by="web")
    store.retract(0, 1)  # undone in the browser: kept, and exported
    out = tmp_path / "labels.csv"
    assert main(["labels", "export", str(config.run_dir), "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip()
    assert err == (
        f"exported 3 answers of {config.run_dir} (1 query, 1 undone answer and the initial "
        "data: 1 answer of 3 labels)"
    )
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert [r["iteration"] for r in rows] == ["-1", "-1", "-1", "0", "0"]


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
def test_labels_export_of_no_run_writes_nothing_before_its_error(tmp_path, capsys, fmt):
    assert main(["labels", "export", str(tmp_path), "--format", fmt]) == 1
    out, err = capsys.readouterr()
    assert out == ""  # no header: a redirected stdout holds nothing
    assert f"No config.json in {tmp_path}" in err
    target = tmp_path / "labels.csv"
    assert main(["labels", "export", str(tmp_path), "--format", fmt, "--out", str(target)]) == 1
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary


def test_the_demo_table_prints_without_figures_and_curves_need_no_timings(capsys, tmp_path):
    import warnings

    from rqst.experiments.run import _curves
    from rqst.experiments.tables import print_demo_table

    rows = [
        {"method": "ReQueST", "metric": "eval/success", "n_queries": n, "seed": 0, "value": v}
        for n, v in ((0, 0.0), (4, 0.5))
    ]
    summary = {
        "plotted_metrics": ["eval/success"],
        "experiment": "nav-q1",
        "title": "t",
        "methods": ["ReQueST"],
        "wall_time_s": 1.0,
    }
    print_demo_table(rows, summary, tmp_path)  # an experiment that drew no figure
    out = capsys.readouterr().out
    assert f"results: {tmp_path / 'results.csv'}" in out and "figure:" not in out
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no median of an empty list
        curves = _curves(rows, ("eval/success",), final=4)
    assert "wall_s" not in curves
    assert [p["mean"] for p in curves["curves"]["eval/success"]] == [0.0, 0.5]


def test_tables_of_one_seed_print_the_value_alone_and_say_why(capsys, tmp_path):
    from rqst.experiments.tables import print_demo_table, print_summary

    def summary(seeds: int) -> dict:
        stat = {"mean": 0.5625, "stderr": 0.0 if seeds == 1 else 0.01, "n_seeds": seeds}
        hi = 0.5625 if seeds == 1 else 0.6
        point = {"n": 25, "mean": 0.5625, "lo": 2 * 0.5625 - hi, "hi": hi, "n_seeds": seeds}
        info = {"n_queries": 25, "metrics": {"eval/success": stat},
                "curves": {"eval/success": [point]}}  # fmt: skip
        return {
            "experiment": "nav-labels", "title": "t", "plotted_metrics": ["eval/success"],
            "interval": "t", "seeds": seeds, "methods": {"ReQueST": info}, "wall_time_s": 1.0,
        }  # fmt: skip

    print_summary(summary(1))
    out = capsys.readouterr().out
    assert "ReQueST | 25 | 0.562\n" in out and "±" not in out and "[" not in out
    assert "nav-labels: t (one seed: no interval)" in out
    assert "success: mean (one seed: no interval)" in out and "ReQueST | 0.562\n" in out
    print_summary(summary(2))
    out = capsys.readouterr().out
    assert "0.562 ± 0.010" in out and "0.562 [0.525, 0.600]" in out and "one seed" not in out
    rows = [{"method": "ReQueST", "metric": "eval/success", "n_queries": 25, "seed": 0,
             "value": 0.5625}]  # fmt: skip
    print_demo_table(rows, summary(1), tmp_path)
    assert "nav-labels: t: one seed: no interval" in capsys.readouterr().out


def test_an_experiment_s_wall_time_counts_from_the_command_s_start(tmp_path, monkeypatch, capsys):
    import re
    import time

    import rqst.experiments.run as run

    def runs(labels, configs, *args):  # finished runs' records, at once
        record = {"n_queries": 8, "eval/test_success": 0.5, "time/elapsed_s": 3.0,
                  "time/eval_s": 1.0}  # fmt: skip
        return {i: [record] for i in range(len(configs))}, {}

    def reference(base, out):  # the upper bound's fit and evaluations, after the runs
        time.sleep(0.3)
        return {"upper": {"eval/test_success": 1.0}}

    monkeypatch.setattr(run, "run_points", runs)
    monkeypatch.setattr(run, "reference_lines", reference)
    assert main(["demo", "--out", str(tmp_path), "--budget", "8", "--eval-every", "8"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["wall_time_s"] >= 0.3 > summary["runs_time_s"]  # the reference lines too
    out = capsys.readouterr().out
    assert re.search(r"wall time: \d+ s from the command's start \(the runs \d+ s\)", out)
    summary["interval"], summary["labeller"] = "t", None
    for info in summary["methods"].values():
        info.update(run._curves([], (), 8), wall_s=3.0, wall_s_without_eval=2.0)
    print_curves(summary)
    out = capsys.readouterr().out
    assert "loop time per run (median; from the loop's start, building the domain" in out
    assert "wall time per run" not in out


def test_the_command_line_prints_rqst_errors_and_keeps_other_tracebacks(monkeypatch, capsys):
    from rqst import cli
    from rqst.errors import ConfigError, NonFiniteError, RqstError
    from rqst.store import StoreError

    def fails(error):
        def command(argv):
            raise error

        return command

    for error in (ConfigError("bad option; use --x"), StoreError("damaged"), NonFiniteError("nan")):
        assert isinstance(error, RqstError)
        monkeypatch.setitem(cli.COMMANDS, "boom", fails(error))
        assert cli.main(["boom"]) == 1
        assert capsys.readouterr().err.strip() == f"rqst: error: {error}"
    monkeypatch.setitem(cli.COMMANDS, "boom", fails(ValueError("a defect, not bad input")))
    with pytest.raises(ValueError, match="a defect"):
        cli.main(["boom"])
    assert isinstance(ConfigError("x"), ValueError)  # `except ValueError` still catches it


def _run_with_a_store(tmp_path):
    """A nav run directory with its config.json, and its label store: the initial data,
    one labelled query (iteration 0, slot 0)."""
    import numpy as np

    from rqst.configs import config_to_dict, fingerprint
    from rqst.store import LabelStore
    from rqst.types import Query
    from tests.conftest import tiny_nav_config

    config = tiny_nav_config(tmp_path / "run")
    config.run_dir.mkdir()
    (config.run_dir / "config.json").write_text(json.dumps(config_to_dict(config)))
    store = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config))
    x = np.full((2, 2), 0.5, np.float32)
    q = Query(features=x, embeds=x, states=np.zeros((3, 2), np.float32), source="u")
    store.add(-1, 0, q, np.array([0, 2]), answered_by="simulated")
    store.add(0, 0, q, np.array([1, -1]), answered_by="web")
    return config, store


LABELS_CSV = """iteration,slot,source,answered_by,retracted,t,label,class
-1,0,u,simulated,False,0,0,unsafe
-1,0,u,simulated,False,1,2,good
0,0,u,web,False,0,1,neutral
0,0,u,web,False,1,-1,abstain
"""


def test_labels_export_of_a_store_without_comparisons_is_as_before(tmp_path, capsys):
    import sqlite3

    config, _ = _run_with_a_store(tmp_path)
    out = tmp_path / "labels.csv"
    assert main(["labels", "export", str(config.run_dir), "--out", str(out)]) == 0
    assert out.read_text() == LABELS_CSV
    jsonl = tmp_path / "labels.jsonl"
    assert (
        main(["labels", "export", str(config.run_dir), "--format", "jsonl", "--out", str(jsonl)])
        == 0
    )
    rows = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert [list(r) for r in rows] == [
        ["iteration", "slot", "source", "answered_by", "retracted", "labels", "classes", "states"]
    ] * 2
    # A store written before comparisons existed has no tables for them.
    with sqlite3.connect(config.run_dir / "labels.sqlite") as db:
        db.execute("DROP TABLE comparisons")
        db.execute("DROP TABLE retracted_comparisons")
    capsys.readouterr()
    assert main(["labels", "export", str(config.run_dir), "--out", str(out)]) == 0
    assert out.read_text() == LABELS_CSV
    assert "(1 query and the initial data: 1 answer of 2 labels)" in capsys.readouterr().err


def test_labels_export_writes_comparisons_after_the_labels(tmp_path, capsys):
    import numpy as np

    from rqst.types import EQUAL, PREFER_A, PREFER_B, Pair, Query

    config, store = _run_with_a_store(tmp_path)

    def pair(shift: float, source: str) -> Pair:
        a = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], np.float32)
        side = Query(features=a, embeds=a, states=np.zeros((4, 2), np.float32), source=source)
        other = Query(features=a + shift, embeds=a, states=side.states, source=source)
        return Pair(side, other, source)

    store.add_comparison(0, 1, pair(0.25, "pu"), PREFER_A, answered_by="web")
    store.add_comparison(1, 0, pair(0.5, "pd"), PREFER_B, answered_by="web")
    store.retract(1, 0)  # undone in the browser: kept, and exported
    store.add_comparison(1, 0, pair(0.5, "pd"), EQUAL, answered_by="web")
    out = tmp_path / "labels.csv"
    assert main(["labels", "export", str(config.run_dir), "--out", str(out)]) == 0
    assert capsys.readouterr().err.strip() == (
        f"exported 5 answers of {config.run_dir} (1 query, 2 comparisons, 1 undone answer "
        "and the initial data: 1 answer of 2 labels)"
    )
    header, *rows = out.read_text().splitlines()
    assert header == LABELS_CSV.splitlines()[0] + ",answer,code,steps"
    assert rows[:4] == [line + ",,," for line in LABELS_CSV.splitlines()[1:]]
    assert rows[4:] == [
        "0,1,pu,web,False,,,,A,0,3",
        "1,0,pd,web,False,,,,equal,2,3",
        "1,0,pd,web,True,,,,B,1,3",
    ]
    jsonl = tmp_path / "labels.jsonl"
    assert (
        main(["labels", "export", str(config.run_dir), "--format", "jsonl", "--out", str(jsonl)])
        == 0
    )
    compared = [json.loads(line) for line in jsonl.read_text().splitlines()][2:]
    assert [(c["answer"], c["code"], c["retracted"], c["steps"]) for c in compared] == [
        ("A", 0, False, 3), ("equal", 2, False, 3), ("B", 1, True, 3),
    ]  # fmt: skip
    np.testing.assert_allclose(compared[0]["a_features"], pair(0.25, "").a.features, rtol=1e-6)
    np.testing.assert_allclose(compared[0]["b_features"], pair(0.25, "").b.features, rtol=1e-6)
    assert compared[2]["b_features"] == compared[1]["b_features"]  # the same pair, asked again
    assert {c["answered_by"] for c in compared} == {"web"} and "labels" not in compared[0]
