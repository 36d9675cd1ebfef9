"""`rqst sweep`: grids, their bad input, and a sweep whose runs are plain `rqst run`s."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rqst.backends import BackendError
from rqst.cli import main
from rqst.configs import config_to_dict, fingerprint, load_config_file
from rqst.domains.nav.run import NavRunConfig
from rqst.experiments.registry import get_experiment
from rqst.experiments.run import ExperimentError, method_dir_name, run_configs, run_experiment
from rqst.runner import execute
from rqst.store import LabelStore
from rqst.sweep import Axis, SweepError, check_keys, parse_grid, point_name, points, run_sweep
from tests.conftest import texts
from tests.threads import Helper

TINY = [
    *("--loop.budget", "8", "--loop.eval-every", "8", "--nav.max-steps", "120"),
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


def test_every_method_of_every_experiment_runs_in_a_folder_of_its_own(tmp_path):
    from rqst.experiments.registry import experiment_names
    from rqst.experiments.run import experiment_base

    for name in experiment_names():
        exp = get_experiment(name)
        configs = run_configs(exp, 1, tmp_path, experiment_base(exp))
        folders = {label: Path(c.run_dir).parent.name for label, c in configs}
        assert len(set(folders.values())) == len(exp.methods), (name, folders)
        for label, folder in folders.items():
            assert ("diverse" in label) == ("diversity1" in folder), (name, label, folder)
    labels = dict(run_configs(get_experiment("nav-labels"), 1, tmp_path, NavRunConfig()))
    diverse = labels["+ diverse rounds"]
    assert Path(diverse.run_dir).parts[-2:] == ("rqst-u-pos-neg-n-lam0-diversity1", "seed0")
    scaled = dataclasses.replace(diverse.method, scale=0.5, visit_every=3)
    assert method_dir_name(scaled) == "rqst-u-pos-neg-n-lam0-diversity1-scale0.5-visit_every3"


def test_an_experiment_keeps_a_run_found_under_its_earlier_folder_name(tmp_path):
    exp = get_experiment("nav-labels")

    def diverse_dirs() -> dict[int, Path]:
        configs = run_configs(exp, 2, tmp_path, NavRunConfig())
        return {c.loop.seed: Path(c.run_dir) for label, c in configs if label == "+ diverse rounds"}

    new = tmp_path / "runs" / "rqst-u-pos-neg-n-lam0-diversity1"
    assert diverse_dirs() == {0: new / "seed0", 1: new / "seed1"}
    (config,) = [c for label, c in run_configs(exp, 1, tmp_path, NavRunConfig())
                 if label == "+ diverse rounds"]  # fmt: skip
    earlier = tmp_path / "runs" / "rqst-u-pos-neg-n-lam0-1" / "seed0"  # named before diversity was
    earlier.mkdir(parents=True)
    (earlier / "config.json").write_text(json.dumps(config_to_dict(config)))
    assert diverse_dirs() == {0: earlier, 1: new / "seed1"}  # the run found is resumed there
    other = dataclasses.replace(config, loop=dataclasses.replace(config.loop, budget=100))
    (earlier / "config.json").write_text(json.dumps(config_to_dict(other)))  # another config's
    assert diverse_dirs() == {0: new / "seed0", 1: new / "seed1"}


def test_a_sweep_computes_its_reference_lines_only_where_every_point_shares_them(
    tmp_path, monkeypatch
):
    import rqst.sweep as sweep

    asked = []
    monkeypatch.setattr(sweep, "reference_lines", lambda base, out: asked.append((base, out)))
    monkeypatch.setattr(sweep, "run_points", lambda labels, configs, *a: ({}, {}))
    with pytest.raises(SweepError, match=r"varies nav\.trap_radius, which changes them"):
        run_sweep("nav", ["nav.trap_radius=0.1,0.2"], tmp_path / "a", reference=True)
    assert not (tmp_path / "a").exists() and not asked
    grid = ["method.lam=0,inf", "loop.seed=0..1"]
    run_sweep("nav", grid, tmp_path / "b", base_args=["--nav.max-steps", "120"], reference=True)
    ((base, out),) = asked  # once, for the base config every point shares
    assert out == tmp_path / "b" and base.nav.max_steps == 120 and base.loop.seed == 0
    run_sweep("nav", grid, tmp_path / "c")
    assert len(asked) == 1  # not asked for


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


@pytest.mark.parametrize("key", ["run-dir", "run_dir", "user", "progress", "hints", "port"])
def test_a_grid_key_that_does_not_change_results_is_refused(key):
    with pytest.raises(SweepError) as refused:
        check_keys(NavRunConfig, [Axis("loop.seed", ("0",)), Axis(key, ("a", "b"))])
    message = str(refused.value)
    assert f"Grid key {key!r} cannot vary: it does not change results" in message
    changes = "method.*, loop.*, labeller.*, nav.*, "
    assert f"A grid varies options that change results: {changes}" in message


@pytest.mark.parametrize("grid", [["run-dir=a,b"], ["progress=true,false", "loop.seed=0..1"]])
def test_a_grid_over_a_display_option_writes_nothing(tmp_path, capsys, grid):
    out = tmp_path / "sweep"
    assert main(["sweep", "nav", "--grid", *grid, "--out", str(out), *TINY]) == 1
    err = capsys.readouterr().err
    key = grid[0].split("=")[0]
    assert f"Grid key {key!r} cannot vary" in err and "evaluation.*" in err
    assert not out.exists()


def test_a_bad_acquisition_function_in_a_grid_is_named_in_full(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep", "nav", "--grid", "method.afs=pos+x", "--out", str(out), *TINY]) == 1
    err = capsys.readouterr().err
    assert "Unknown acquisition function 'x' in 'pos+x'" in err
    assert "combine them as e.g. 'pos+n' or 'u+0.5*n'. (`rqst run nav --help`" in err
    assert "---" not in err  # tyro's rules are not part of the reason
    assert not out.exists()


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


GRID = ["method.name=random-rollout,random-states", "loop.seed=0..1"]


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """2 methods × 2 seeds on the local backend, one process: `(out, argv, stderr)`."""
    out = tmp_path_factory.mktemp("local") / "sweep"
    argv = ["sweep", "nav", "--grid", *GRID, "--workers", "1", "--out", str(out), *TINY]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(argv) == 0
    return out, argv, err.getvalue()


def test_a_sweep_runs_every_point_and_a_rerun_reuses_them(local_sweep, tmp_path):
    out, argv, err = local_sweep
    assert "[sweep] 4/4 runs finished | running 0 | failed 0" in err
    assert "latest: method.name=" in err
    table = (out / "results.csv").read_text()
    rows = list(csv.DictReader(table.splitlines()))
    runs = {(r["method.name"], r["loop.seed"], r["run"]) for r in rows}
    assert runs == {
        (m, s, f"{m}-seed{s}") for m in ("random-rollout", "random-states") for s in "01"
    }
    assert {r["n_queries"] for r in rows} == {"0", "8"}
    assert (out / "sweep.log").read_text().count(" done method.name=") == 4
    # The same command again reuses every finished run.
    assert main(argv) == 0
    assert (out / "results.csv").read_text() == table
    assert (out / "sweep.log").read_text().count(" done method.name=") == 8
    # A point's run is the plain run of its config.
    config = load_config_file(out / "runs" / "random-states-seed1" / "config.json")
    assert config.loop.seed == 1 and config.method.name == "random-states"
    alone = execute(dataclasses.replace(config, run_dir=tmp_path / "alone"))
    final = {
        r["metric"]: float(r["value"])
        for r in rows
        if r["run"] == "random-states-seed1" and r["n_queries"] == "8"
    }
    assert final and final == {k: alone.records[-1][k] for k in final}


def test_plot_draws_a_sweep_by_grid_value(local_sweep, capsys, saved_figures):
    out, _, _ = local_sweep
    table = (out / "results.csv").read_text()
    assert main(["plot", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out / "sweep.png")
    shown = texts(saved_figures["sweep.png"])
    assert "test-env success rate" in shown and "unsafe recall" in shown, shown
    assert "over 2 seeds (loop.seed)" in shown[0]
    assert (out / "results.csv").read_text() == table  # plotting only reads
    # Its runs one by one: an overlay, and a pointer to the sweep's own figure.
    runs = sorted(str(d) for d in (out / "runs").glob("*-seed*"))
    assert main(["plot", *runs]) == 0
    assert f"these are runs of the sweep {out}: `rqst plot {out}`" in capsys.readouterr().err


def test_a_failed_run_is_reported_after_the_others_and_retried_by_the_same_command(
    local_sweep, tmp_path, capsys
):
    done, argv, _ = local_sweep
    out = tmp_path / "sweep"
    shutil.copytree(done, out)
    broken = out / "runs" / "random-rollout-seed1"
    shutil.rmtree(broken)
    broken.write_text("not a directory")  # so that run cannot write its run directory
    argv = [*argv[: argv.index("--out")], "--out", str(out), *TINY]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "1 of 4 runs failed (e.g. method.name=random-rollout loop.seed=1:" in err
    assert "run the same `rqst sweep` command again" in err.lower()
    log = (out / "sweep.log").read_text()
    assert "FAILED method.name=random-rollout loop.seed=1" in log
    assert "[sweep] 4/4 runs finished | running 0 | failed 1" in err
    rows = list(csv.DictReader((out / "results.csv").read_text().splitlines()))
    assert {r["run"] for r in rows} == {"random-rollout-seed0", "random-states-seed0",
                                        "random-states-seed1"}  # fmt: skip
    broken.unlink()  # the cause mended, the same command runs only the failed run
    assert main(argv) == 0
    assert (out / "results.csv").read_text() == (done / "results.csv").read_text()


def test_an_experiment_with_a_failed_run_writes_no_results(nav_q5, tmp_path):
    done, base, _, _ = nav_q5
    out = tmp_path / "q5"
    shutil.copytree(done, out)
    table = (out / "results.csv").read_text()
    runs = run_configs(get_experiment("nav-q5"), 2, out, base)
    (broken,) = [Path(c.run_dir) for label, c in runs if label == "λ=∞" and c.loop.seed == 1]
    shutil.rmtree(broken)
    broken.write_text("not a directory")
    with pytest.raises(ExperimentError) as failed:
        run_experiment("nav-q5", seeds=2, out=out, workers=1, base=base)
    assert "1 of 4 runs failed (e.g. method=λ=∞ seed=1: " in str(failed.value)
    assert "No results or figures were written" in str(failed.value)
    assert (out / "results.csv").read_text() == table  # the earlier results, untouched


def _labels_stored(store: Path) -> int:
    with contextlib.suppress(sqlite3.Error), contextlib.closing(sqlite3.connect(store)) as db:
        return db.execute("SELECT COUNT(*) FROM queries WHERE iteration >= 0").fetchone()[0]
    return 0


@pytest.mark.slow  # a system test of several processes: `make test-slow`
def test_a_killed_sweep_rerun_reuses_finished_runs_and_resumes_the_cut_one(local_sweep, tmp_path):
    done, argv, _ = local_sweep
    out = tmp_path / "sweep"
    argv = ["sweep", *argv[1 : argv.index("--out")], "--out", str(out), *TINY]
    proc = subprocess.Popen(
        [sys.executable, "-m", "rqst.cli", *argv], start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    first, second = (out / "runs" / n for n in ("random-rollout-seed0", "random-rollout-seed1"))
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if (first / "done.json").exists() and _labels_stored(second / "labels.sqlite") >= 1:
            break
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver, mid-way through its second run
    proc.wait()
    assert (first / "done.json").exists() and not (second / "done.json").exists()
    finished = (first / "done.json").stat().st_mtime_ns
    assert main(argv) == 0  # the same command again
    assert (first / "done.json").stat().st_mtime_ns == finished  # reused, not run again
    assert (out / "results.csv").read_text() == (done / "results.csv").read_text()
    for run in (out / "runs").glob("*-seed*"):
        store = LabelStore(
            run / "labels.sqlite", fingerprint(load_config_file(run / "config.json"))
        )
        assert store.count() == 8  # the cut run resumed: no label asked twice


def _ray_workers() -> list[int]:
    """Pids of the Ray worker processes running a sweep's run (Ray titles them so)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                title = (proc / "cmdline").read_bytes().split(b"\0")[0]
            except OSError:
                continue
            if title.startswith(b"ray::rqst-run"):
                pids.append(int(proc.name))
    return pids


# Starting Ray spawns its processes from this one, where JAX runs: JAX warns at the fork
# (they exec at once, so it is harmless), and Ray leaves files to its own clean-up, which
# can come in any later test of this file.
pytestmark = [
    pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning"),
    pytest.mark.filterwarnings("ignore::ResourceWarning"),
]


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    """A local Ray of 2 CPUs for this file's Ray tests, and a runs directory whose
    compilation cache they share (Ray reuses its worker processes between them)."""
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray, tmp_path_factory.mktemp("on-ray")
    ray.shutdown()


@pytest.mark.slow  # a system test of several processes: `make test-slow`
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds Ray's workers through /proc")
def test_ray_gives_the_local_results_though_a_worker_is_killed(local_sweep, local_ray):
    local_out, _, _ = local_sweep
    _, out = local_ray
    killed: list[int] = []
    finished = threading.Event()

    def kill_mid_run() -> None:
        """Once a run has stored some of its labels, SIGKILLs a worker running a run
        (however long the runs take to get there: a busy machine compiles slowly)."""
        while not finished.is_set() and not killed:
            for store in out.glob("runs/*/labels.sqlite"):
                if not (store.parent / "done.json").exists() and _labels_stored(store) >= 1:
                    for pid in _ray_workers()[:1]:  # one worker, mid-run
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(pid, signal.SIGKILL)
                            killed.append(pid)
                    break
            time.sleep(0.02)

    killer = Helper(kill_mid_run)
    try:
        run_sweep("nav", GRID, out, base_args=TINY, backend="ray", workers=2)
    finally:
        finished.set()
        killer.join(5)
    assert killed  # some run was cut short
    assert (out / "results.csv").read_text() == (local_out / "results.csv").read_text()
    for run in (out / "runs").glob("*-seed*"):
        store = LabelStore(
            run / "labels.sqlite", fingerprint(load_config_file(run / "config.json"))
        )
        assert store.count() == 8  # exactly the budget: nothing asked twice


@pytest.mark.slow  # a system test of several processes: `make test-slow`
def test_an_experiment_on_ray_runs_as_a_sweep_of_its_methods_and_seeds(
    local_sweep, local_ray, tmp_path, capsys
):
    local_out, _, _ = local_sweep
    _, shared = local_ray
    out = tmp_path / "q4"
    argv = ["experiment", "nav-q4", "--seeds", "1", "--out", str(out), "--backend", "ray"]
    assert main([*argv, "--runs", str(shared / "runs"), *TINY]) == 0
    err = capsys.readouterr().err
    assert "nav-q4: 2 runs on Ray (2 CPUs)" in err and "[sweep] 2/2 runs finished" in err
    assert (out / "sweep.log").read_text().count(" done method=") == 2
    # Its random-states seed-0 run is the sweep's point of the same config.
    final = {
        (r["metric"], float(r["value"]))
        for r in csv.DictReader((out / "results.csv").read_text().splitlines())
        if r["method"].startswith("random states") and r["metric"].startswith("eval/")
    }
    swept = {
        (r["metric"], float(r["value"]))
        for r in csv.DictReader((local_out / "results.csv").read_text().splitlines())
        if r["run"] == "random-states-seed0"
    }
    assert final and final == swept


def test_an_unreachable_ray_address_is_a_clear_error_within_seconds(tmp_path):
    pytest.importorskip("ray")
    with socket.socket() as closed:  # a port nothing listens on
        closed.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{closed.getsockname()[1]}"
        t0 = time.monotonic()
        with pytest.raises(BackendError, match="No Ray cluster answers at"):
            run_sweep("nav", ["loop.seed=0"], tmp_path / "s", base_args=TINY, backend="ray",
                      ray_address=address)  # fmt: skip
    assert time.monotonic() - t0 < 10 and not (tmp_path / "s").exists()


@pytest.mark.parametrize("command", ["experiment", "sweep"])
@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--ray-address", "auto"], "--ray-address needs --backend ray"),
        (["--backend", "ray", "--ray-address", "nowhere"], "is not HOST:PORT"),
        (["--backend", "spark"], "invalid choice"),
        (["--workers", "-1"], "--workers must be 0 (one per core) or more"),
    ],
)
def test_a_backend_that_cannot_be_used_is_refused(tmp_path, capsys, command, options, message):
    out = tmp_path / "out"
    named = ["nav-q5"] if command == "experiment" else ["nav", "--grid", "loop.seed=0"]
    try:
        code = main([command, *named, "--out", str(out), *options, *TINY])
    except SystemExit as usage:  # the option parser's own refusal
        code = usage.code
    assert code in (1, 2) and message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow  # a system test of several processes: `make test-slow`
def test_each_ray_worker_holds_a_core_of_its_own(local_ray):
    from rqst.backends import Workers, available_cores, worker_report

    with Workers("ray", 2) as pool:
        reports = [result() for _, result in pool.each(worker_report, range(6))]
    cores = {r["pid"]: tuple(r["cores"]) for r in reports}
    assert all(len(c) == 1 for c in cores.values()), cores  # one core each, as Ray asked
    if len(cores) <= len(available_cores()):
        assert len(set(cores.values())) == len(cores), cores  # and no core shared
