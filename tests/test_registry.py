"""One explicit domain registry, open to other packages through the `rqst.domains` entry
point; the example package in examples/line_domain is run through `rqst run` by name."""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest

from rqst import registry
from rqst.cli import main
from rqst.configs import ConfigError, config_from_dict
from rqst.registry import DomainRegistryError, domain_names, get_domain, register_domain

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "line_domain"


@pytest.fixture
def line_package(tmp_path, monkeypatch):
    """Installs examples/line_domain as pip would for discovery: its source on sys.path
    and a dist-info whose entry_points.txt is the one its pyproject.toml declares."""
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    site = tmp_path / "site"
    info = site / f"rqst_line-{project['version']}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n"
    )
    lines = ["[rqst.domains]"] + [
        f"{name} = {target}" for name, target in project["entry-points"]["rqst.domains"].items()
    ]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    monkeypatch.syspath_prepend(str(EXAMPLE / "src"))
    monkeypatch.syspath_prepend(str(site))
    yield
    registry._LOADED.pop("line", None)


def test_unknown_domain_lists_every_registered_domain():
    with pytest.raises(
        ConfigError,
        match=r"Unknown domain 'chess'; choose one of \['carracing', 'gym', 'mnist', 'nav'",
    ):
        config_from_dict({"domain": "chess"})
    with pytest.raises(ConfigError, match="must name its domain"):
        config_from_dict({})


@pytest.mark.slow  # end to end (a package installed and its experiment run): `make test-slow`
def test_a_package_adds_a_domain_through_the_entry_point(line_package, tmp_path, capsys):
    assert "line" in domain_names()
    assert main(["--help"]) == 0
    assert "line" in capsys.readouterr().out
    assert main(["experiment", "--help"]) == 0
    assert "line-q4" in capsys.readouterr().out
    run_dir = tmp_path / "run"
    flags = ["--loop.budget", "8", "--loop.eval-every", "4", "--no-progress"]
    assert main(["run", "line", "--run-dir", str(run_dir), *flags]) == 0
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["n_queries"] for r in records] == [0, 4, 8]
    assert json.loads((run_dir / "config.json").read_text())["domain"] == "line"
    # A finished plug-in run resumes by its directory alone, in a process that never
    # named the domain (the registry finds it from config.json).
    registry._LOADED.pop("line", None)
    assert main(["run", "--resume", str(run_dir)]) == 0
    # Its experiment runs through the same entry point.
    out_dir = tmp_path / "exp"
    argv = ["experiment", "line-q4", "--seeds", "1", "--workers", "1", "--out", str(out_dir)]
    assert main([*argv, *flags]) == 0
    summary = json.loads((out_dir / "summary.json").read_text())
    assert set(summary["methods"]) == {"ReQueST", "random states"}
    assert (out_dir / "line-q4.png").exists()


def test_a_domain_offers_only_its_own_methods(line_package, tmp_path, capsys):
    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit):
        main(["run", "line", "--method.name", "random-rollout", "--run-dir", str(run_dir)])
    assert "random-rollout" in capsys.readouterr().err
    assert not run_dir.exists()


def test_broken_or_inconsistent_domains_are_clear_errors(tmp_path, capsys):
    def broken():
        raise ImportError("no module named 'rqst_missing'")

    register_domain("broken", broken)
    nav = get_domain("nav")
    register_domain("misnamed", lambda: nav)
    try:
        with pytest.raises(DomainRegistryError, match=r"'broken' .* failed to load: ImportError"):
            get_domain("broken")
        with pytest.raises(DomainRegistryError, match="the two names must agree"):
            get_domain("misnamed")
        register_domain("classless", lambda: replace(nav, run_config=type("C", (), {})))
        with pytest.raises(DomainRegistryError, match="names no Domain class"):
            get_domain("classless")
        assert main(["run", "broken", "--run-dir", str(tmp_path / "r")]) == 1
        assert "failed to load" in capsys.readouterr().err
        # One broken package hides no other domain's experiments.
        from rqst.experiments.registry import experiment_names

        assert "nav-q1" in experiment_names() and "mnist-q1" in experiment_names()
    finally:
        registry._EXTRA.pop("broken")
        registry._EXTRA.pop("misnamed")
        registry._EXTRA.pop("classless")
