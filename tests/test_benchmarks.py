"""Every benchmark module runs at `--smoke` size and prints its figures, so a change that
breaks one (an API it calls, a field it builds) fails here rather than in `make bench`.

Each runs through its `main(argv)`, on the same functions as at full size: in this process,
or in its own as `make bench` runs it where it serves a web app or measures whole commands.
Those needing several processes (Ray, whole commands), Car Racing's prepared world model (a
minute to make) or the web app's sessions (two runs behind its server) are in the second
tier; so are the ReQueST runs and MPC episodes of `run.py`, `planner.py` and
`mnist_bench.py` (about 100 s more, which the first tier's ten-minute budget does not
have; the rest of the suite runs the same loop and agent at its own tiny sizes).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"

FAST = ("interval_coverage", "mnist_bench", "carracing_bench")
SLOW = ("planner", "run", "ray_bench", "web_bench", "carracing_diagnostics", "carracing_planner")


def test_every_benchmark_module_is_run_here():
    assert {p.stem for p in BENCHMARKS.glob("*.py")} == {*FAST, *SLOW}
    assert not set(FAST) & set(SLOW)


def _main(name: str, monkeypatch):
    """The module's `main`, imported as `benchmarks/run.py` runs it (its directory on the
    path, so it imports its neighbours by name)."""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    for module in (*FAST, *SLOW):  # fresh, in case another test imported one
        monkeypatch.delitem(sys.modules, module, raising=False)
    return __import__(name).main


def _rows(out: str, name: str) -> dict[str, str]:
    """The final table of `run.py`-style output (a header line `benchmark … median …`),
    by row name; each row's figure is a finite number."""
    lines = out.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("benchmark "))
    rows = {}
    for line in lines[start + 1 :]:
        label, _, rest = line.partition("  ")
        figure = rest.split()[0]
        assert math.isfinite(float(figure)), (name, line)
        rows[label.strip()] = figure
    assert rows, name
    return rows


def _finite(value, where: str = "") -> None:
    """Every number in a JSON value is finite (NaN and infinities fail), but rank
    correlations (`rho_…`): at smoke size a score can be the same for every proposal, and
    its correlation is undefined."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not k.startswith("rho_"):
                _finite(v, f"{where}/{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _finite(v, f"{where}[{i}]")
    elif isinstance(value, float):
        assert math.isfinite(value), where


def test_interval_coverage(monkeypatch, capsys):
    assert _main("interval_coverage", monkeypatch)(["--smoke"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    body = rows[1:]  # after the header
    assert len(body) == 9
    for line in body:
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert all(0.0 <= float(c) <= 1.0 for c in cells[2:]), line


def test_mnist_bench(monkeypatch, capsys):
    _main("mnist_bench", monkeypatch)(["--smoke", "--skip-run"])
    report = json.loads(capsys.readouterr().out)
    _finite(report)
    assert report["vae_s"] > 0 and set(report) >= {"query_s/u", "query_s/n", "query_steps/u"}


@pytest.mark.slow
def test_mnist_bench_runs(monkeypatch, capsys):
    _main("mnist_bench", monkeypatch)(["--smoke"])
    report = json.loads(capsys.readouterr().out)
    _finite(report)
    assert report["curve/rqst"][-1][0] == 2  # the run reached its budget
    assert set(report) >= {"run_s/rqst", "run_s/random-rollout"}


@pytest.mark.slow
def test_planner(monkeypatch, capsys, tmp_path):
    main = _main("planner", monkeypatch)
    main(["models", str(tmp_path), "--smoke"])
    assert {p.name for p in tmp_path.iterdir()} == {"geometry-0.json", "upper-0.eqx", "rqst-0.eqx"}
    capsys.readouterr()
    main(["evaluate", str(tmp_path), "--smoke"])
    evaluated = json.loads(capsys.readouterr().out)
    main(["seeds", str(tmp_path), "--smoke"])
    seeds = json.loads(capsys.readouterr().out)
    for report in (evaluated, seeds):
        _finite(report)
    assert set(evaluated["rows"]) == {"upper-0", "rqst-0"}
    assert sum(evaluated["summary"]["upper"][k] for k in ("success", "crash", "stall")) == 1
    assert len(seeds["rows"]) == 1


def test_carracing_bench(monkeypatch, capsys):
    assert _main("carracing_bench", monkeypatch)(["--smoke"]) == 0
    rows = _rows(capsys.readouterr().out, "carracing_bench")
    assert len(rows) == 9
    assert "carracing: VAE training, frames/s (batch 8, 64×64)" in rows


def _script(*argv: str) -> str:
    """The stdout of `python benchmarks/ARGV…` run as `make bench` runs it: in its own
    process (the labelling app's server and its logging stay out of this one)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run(
        [sys.executable, str(BENCHMARKS / argv[0]), *argv[1:]],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return done.stdout


@pytest.mark.slow
def test_web_bench():
    """A 4-answer session through the labelling app's HTTP API per domain and one of nav
    comparisons (no browser; second tier for its cost: three runs behind the app's
    server, about 80 s)."""
    rows = _rows(_script("web_bench.py", "--smoke"), "web_bench")
    for name in ("nav", "mnist", "nav comparisons"):
        assert f"{name} web: first query ready after start" in rows, (name, rows)
        assert f"{name} web: label → next query, median of 3" in rows, (name, rows)
        assert f"{name} web: label → next query, worst" in rows, (name, rows)
    assert len(rows) == 9, rows


@pytest.mark.slow
def test_ray_bench():
    """In its own process, as `make bench` runs it: Ray forks workers, which JAX's threads
    in this process would warn of."""
    pytest.importorskip("ray")
    lines = _script("ray_bench.py", "--smoke").splitlines()
    assert len(lines) == 8
    for line in lines:
        assert line.endswith(" ms") and math.isfinite(float(line.split()[-2])), line


@pytest.fixture
def prepared_copy(smoke_prepared, tmp_path):
    """The smoke world model, copied: the benchmarks fit further models beside it."""
    return Path(shutil.copytree(smoke_prepared, tmp_path / "prepared"))


def _on_smoke_world_model(name, monkeypatch, capsys, prepared, tmp_path):
    """Runs Car Racing benchmark `name` at smoke size on the smoke world model: (its
    `main`, what it printed, its JSON report, every number of it checked finite)."""
    main = _main(name, monkeypatch)
    out = tmp_path / f"{name}.json"
    argv = ["--prepared", str(prepared), "--preset", "smoke", "--smoke", "--json", str(out)]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    _finite(report)
    return main, capsys.readouterr().out, report


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")  # see `_finite`
def test_carracing_diagnostics(monkeypatch, capsys, prepared_copy, tmp_path):
    _, printed, report = _on_smoke_world_model(
        "carracing_diagnostics", monkeypatch, capsys, prepared_copy, tmp_path
    )
    assert "upper bound's agent on 1 tracks × 10 steps" in printed
    for part in ("plan_against_world", "proposals_against_world", "relabelled"):
        assert report[part], part
    assert report["upper_bound_agent"]["seconds"] > 0


@pytest.mark.slow
def test_carracing_planner(monkeypatch, capsys, prepared_copy, tmp_path):
    main, printed, report = _on_smoke_world_model(
        "carracing_planner", monkeypatch, capsys, prepared_copy, tmp_path
    )
    assert "learning check" in printed
    expected = {*main.__globals__["ROWS"]} - {"disagreement"} | {"disagreement-k1"}
    assert set(report["rows"]) == expected


@pytest.mark.slow
def test_run_whole(prepared_copy):
    """All of `make bench` at smoke size but Ray's and the web sessions' rows, which
    `test_ray_bench` and `test_web_bench` run through the same functions: the runs, the
    experiments (each a process) and Car Racing (its domain's figures and car-q1 on the
    smoke world model)."""
    out = _script(
        "run.py", "--smoke", "--skip-ray", "--skip-web", "--carracing-prepared", str(prepared_copy)
    )
    rows = _rows(out, "run")
    assert "nav: one ReQueST run (4 queries, eval every 4)" in rows
    assert "mnist: one ReQueST run (2 queries, eval every 2)" in rows
    assert "`rqst experiment car-q1 (smoke)` wall time" in rows
    assert any(name.startswith("carracing: one ReQueST run") for name in rows)
