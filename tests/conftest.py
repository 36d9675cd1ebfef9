"""Shared fixtures: tiny configs that keep tests fast on a 2-core machine."""

from __future__ import annotations

import os

# Speed only: the tests' programs are tiny, so compiling them costs far more than running
# them, and LLVM's optimisation level 0 halves XLA's compile time (the same HLO passes run;
# only machine-code optimisation is skipped). Set before JAX starts its backend; spawned
# workers inherit it. Benchmarks (`make bench`) run at XLA's default level.
os.environ["XLA_FLAGS"] = (
    f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
)

import gc
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import jax
import pytest

from rqst.agent import MpcConfig
from rqst.backends import enable_compile_cache
from rqst.domains.nav.config import NavConfig, NavEvalConfig
from rqst.domains.nav.run import NavRunConfig
from rqst.loop import LoopConfig, SimulatedUser
from rqst.optimize import OptimConfig
from tests.web_helpers import CHROMIUM

_XLA_CACHE: list[str] = []


def pytest_configure(config: pytest.Config) -> None:
    """Speed only: many tests build fresh jitted functions whose programs are identical
    (every `run_loop` makes its own), so a persistent compilation cache for the session
    compiles each program once. Tracing, which the compile-once tests count, is unchanged."""
    del config
    _XLA_CACHE.append(tempfile.mkdtemp(prefix="rqst-xla-"))
    enable_compile_cache(Path(_XLA_CACHE[0]), min_compile_time_s=0.0)


def pytest_unconfigure(config: pytest.Config) -> None:
    del config
    for path in _XLA_CACHE:
        shutil.rmtree(path, ignore_errors=True)


# Test processes (pytest-xdist, `--dist loadgroup`) build session and module fixtures
# each for itself: tests sharing an expensive one go to one process, as a group.
_SHARED_BY_DIRECTORY = ("carracing", "mnist")  # their conftest's session fixtures


SECOND_TIER_FIXTURES = ("smoke_prepared",)
"""Fixtures whose tests go to the second tier (`make test-slow`) by using them: Car Racing's
prepared world model (a minute of both cores to make)."""


@pytest.hookimpl(tryfirst=True)  # before `-m 'not slow'` deselects
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    del config
    for item in items:
        fixtures = getattr(item, "fixturenames", ())
        if item.get_closest_marker("browser") or any(f in fixtures for f in SECOND_TIER_FIXTURES):
            item.add_marker(pytest.mark.slow)
        if item.get_closest_marker("browser") and CHROMIUM is None:
            if os.environ.get("CI"):  # there `.ci/run` installs it: its absence is a failure
                item.add_marker(pytest.mark.usefixtures("_chromium_required"))
            else:
                item.add_marker(pytest.mark.skip(reason=_NO_CHROMIUM))
        group = _fixture_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


_NO_CHROMIUM = "no chromium, which the browser tests drive (apt-get install chromium)"


@pytest.fixture
def _chromium_required() -> None:
    pytest.fail(f"browser tests need Debian's chromium in CI: {_NO_CHROMIUM}")


def pytest_report_header(config: pytest.Config) -> str:
    """One line saying what the browser tests will do here."""
    del config
    if CHROMIUM is None:
        return f"browser tests: skipped ({_NO_CHROMIUM})"
    return f"browser tests: run with {CHROMIUM}, in `make test-slow`"


def _fixture_group(item: pytest.Item) -> str | None:
    path = Path(str(item.path))
    if path.parent.name in _SHARED_BY_DIRECTORY:
        return path.parent.name
    info = getattr(item, "_fixtureinfo", None)
    defs = info.name2fixturedefs if info is not None else {}
    if "nav_q5" in defs:
        return "nav_q5"
    if "smoke_prepared" in defs:  # made once, in the process of the Car Racing tests
        return "carracing"
    shared = [n for n, d in defs.items() if d[-1].scope == "module" and not n.startswith("_")]
    return f"{path.parent.name}/{path.stem}" if shared else None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Frees each module's compiled programs when it ends. Every loaded XLA executable
    holds memory mappings, and one process may hold at most vm.max_map_count (65,530 by
    default) of them: the whole suite in one process would pass that and crash."""
    yield
    jax.clear_caches()
    gc.collect()


class InterruptingUser(SimulatedUser):
    """The domain's simulated user, killed (Ctrl-C) when asked past `after` queries."""

    def __init__(self, domain, after: int) -> None:
        super().__init__(domain)
        self.asked, self.after = 0, after

    def label(self, queries):
        if self.asked >= self.after:
            raise KeyboardInterrupt
        self.asked += len(queries)
        return super().label(queries)


def install_entry_points(site: Path, monkeypatch, package: str, entry_points: str) -> None:
    """A package named `package` installed as pip installs one (its dist-info in `site`,
    on the path), declaring `entry_points` (the text of its entry_points.txt)."""
    info = site / f"{package.replace('-', '_')}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {package}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)
    monkeypatch.syspath_prepend(str(site))


TINY_MPC = MpcConfig(
    horizon=100,
    replan_every=50,
    action_repeat=5,
    n_restarts=2,
    first=OptimConfig(lr=0.1, max_steps=30, patience=10),
    replan=OptimConfig(lr=0.1, max_steps=10, patience=5),
)


RQST_AS_FROM_A_TERMINAL = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "from rqst.cli import main; sys.exit(main(sys.argv[1:]))"
)
"""`python -c` code running `rqst ARGS` with Ctrl-C handled as in a terminal, even where
the test runner was started in the background (a shell starts a background job with
SIGINT ignored, and a child inherits that)."""


def tiny_nav_config(run_dir: Path, **loop_overrides) -> NavRunConfig:
    """A nav run of a few iterations with a cheap agent evaluation."""
    loop = replace(LoopConfig(budget=8, eval_every=4), **loop_overrides)
    return NavRunConfig(
        run_dir=run_dir,
        loop=loop,
        nav=NavConfig(max_steps=150),
        evaluation=NavEvalConfig(n_episodes=1, train_env=False, mpc=TINY_MPC),
        progress=False,
    )


@pytest.fixture
def tiny_config(tmp_path: Path) -> NavRunConfig:
    return tiny_nav_config(tmp_path / "run")


@pytest.fixture(scope="session")
def nav_q5(tmp_path_factory):
    """One nav-q5 experiment on one worker (2 methods × 2 seeds), run once per session and
    shared by the tests that read it, re-run it, or compare other workers' results with it:
    `(out, base config, summary, results rows as first written)`."""
    from rqst.experiments.run import run_experiment
    from rqst.results import read_results

    tmp = tmp_path_factory.mktemp("q5")
    base = tiny_nav_config(tmp / "unused")
    out = tmp / "q5"
    summary = run_experiment("nav-q5", seeds=2, out=out, workers=1, base=base)
    return out, base, summary, read_results(out / "results.csv")


@pytest.fixture(scope="session")
def smoke_prepared(tmp_path_factory):
    """The smoke world model, prepared once per test session and shared by every test that
    needs one (Car Racing's, the benchmarks'): read it; copy it before damaging it."""
    from rqst.cli import main

    root = tmp_path_factory.mktemp("smoke-world-model")
    assert (
        main(["carracing", "prepare", "--preset", "smoke", "--out", str(root), "--no-progress"])
        == 0
    )
    return root


@pytest.fixture
def saved_figures(monkeypatch) -> dict[str, object]:
    """Every matplotlib figure saved during the test, by file name (still written), so a
    test asserts what a figure shows rather than how large its file is."""
    from matplotlib.figure import Figure

    saved: dict[str, object] = {}
    real = Figure.savefig

    def record(self, fname, *args, **kwargs):
        saved[Path(str(fname)).name] = self
        return real(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", record)
    return saved


def texts(fig) -> list[str]:
    """A figure's titles, axis labels, tick labels and legend entries, in order."""
    out = [fig.get_suptitle()] if fig.get_suptitle() else []
    for ax in fig.axes:
        out += [ax.get_title(), ax.get_xlabel(), ax.get_ylabel()]
        out += [t.get_text() for t in ax.get_xticklabels()]
        legend = ax.get_legend()
        out += [t.get_text() for t in legend.get_texts()] if legend else []
    for legend in fig.legends:
        out += [t.get_text() for t in legend.get_texts()]
    return [t for t in out if t]
