"""Run directories, config files and resume."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from rqst.configs import (
    SHOWN,
    ConfigError,
    config_from_dict,
    config_to_dict,
    fingerprint,
    load_config_file,
    not_fingerprinted,
)
from rqst.domains.nav.run import NavRunConfig
from rqst.loop import MethodConfig
from rqst.runner import RunDirError, execute, is_complete, resume
from rqst.store import LabelStore


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run_dir.iterdir()) if p.is_file()}


def _strip_times(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


def test_execute_writes_the_run_directory(tiny_config):
    result = execute(tiny_config)
    run_dir = tiny_config.run_dir
    for name in ("config.json", "metrics.jsonl", "labels.sqlite", "labels.npz", "done.json"):
        assert (run_dir / name).exists(), name
    assert is_complete(run_dir)
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["n_queries"] for x in lines] == [0, 4, 8]
    assert result.records[-1]["n_queries"] == 8
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(tiny_config))
    assert store.count() == 8
    assert load_config_file(run_dir / "config.json") == tiny_config


def test_existing_run_directory_is_protected(tiny_config):
    execute(tiny_config)
    before = _snapshot(tiny_config.run_dir)
    with pytest.raises(RunDirError, match="already holds this run"):
        execute(tiny_config)
    other = replace(tiny_config, method=MethodConfig(afs=("u",)))
    with pytest.raises(RunDirError, match="different config"):
        execute(other)
    assert _snapshot(tiny_config.run_dir) == before


def test_resume_of_a_finished_run_adds_nothing(tiny_config):
    first = execute(tiny_config)
    again = resume(tiny_config.run_dir, progress=False)
    assert _strip_times(again.records) == _strip_times(first.records)
    store = LabelStore(tiny_config.run_dir / "labels.sqlite", fingerprint(tiny_config))
    assert store.count() == tiny_config.loop.budget


def test_config_round_trip_keeps_infinity(tmp_path):
    config = NavRunConfig(run_dir=tmp_path, method=MethodConfig(lam=math.inf))
    data = json.loads(json.dumps(config_to_dict(config)))
    assert data["method"]["lam"] == "inf"
    assert config_from_dict(data) == config


def test_bad_config_files_are_clear_errors(tmp_path):
    data = config_to_dict(NavRunConfig(run_dir=tmp_path))
    data["loop"]["budgett"] = 3
    with pytest.raises(ConfigError, match=r"Unknown field\(s\) \['budgett'\].*valid fields"):
        config_from_dict(data)
    data = config_to_dict(NavRunConfig(run_dir=tmp_path))
    data["loop"]["budget"] = "many"
    with pytest.raises(ConfigError, match=r"config\.loop\.budget must be an integer"):
        config_from_dict(data)
    data = config_to_dict(NavRunConfig(run_dir=tmp_path))
    data["method"]["lam"] = -1.0
    with pytest.raises(ConfigError, match="λ must be >= 0"):
        config_from_dict(data)
    with pytest.raises(ConfigError, match="Unknown domain 'chess'"):
        config_from_dict({"domain": "chess"})
    bad = tmp_path / "config.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config_file(bad)
    with pytest.raises(ConfigError, match=r"No config\.json"):
        load_config_file(tmp_path / "missing" / "config.json")


def test_fingerprint_ignores_only_where_and_how_it_is_shown(tmp_path):
    a = NavRunConfig(run_dir=tmp_path / "a", progress=True)
    b = NavRunConfig(run_dir=tmp_path / "b", progress=False)
    assert fingerprint(a) == fingerprint(b)
    assert fingerprint(a) != fingerprint(replace(a, method=MethodConfig(lam=1.0)))


def test_a_field_is_outside_the_fingerprint_by_its_declaration():
    @dataclass(frozen=True)
    class Shown(NavRunConfig):
        run_dir: Path = Path("elsewhere")  # a new default keeps it outside
        theme: str = field(default="dark", metadata=SHOWN)
        budget_note: str = "x"  # undeclared: it changes the fingerprint

    shared = ("run_dir", "progress", "user", "hints", "port", "host", "browser", "log")
    assert not_fingerprinted(Shown) == (*shared, "theme")
    a = Shown()
    assert fingerprint(a) == fingerprint(replace(a, theme="light", run_dir=Path("b")))
    assert fingerprint(a) != fingerprint(replace(a, budget_note="y"))


def test_a_nested_field_declared_shown_is_outside_the_fingerprint_too():
    from rqst.domains.nav.config import NavEvalConfig

    @dataclass(frozen=True)
    class Eval(NavEvalConfig):
        colour: str = field(default="red", metadata=SHOWN)

    @dataclass(frozen=True)
    class Nested(NavRunConfig):
        evaluation: Eval = field(default_factory=Eval)

    a = Nested()
    assert fingerprint(a) == fingerprint(replace(a, evaluation=replace(a.evaluation, colour="b")))
    assert fingerprint(a) != fingerprint(replace(a, evaluation=replace(a.evaluation, n_episodes=2)))


def test_every_registered_domain_config_round_trips(tmp_path):
    from rqst.registry import domain_names, get_domain

    assert {"nav", "mnist"} <= set(domain_names())
    for name in domain_names():
        spec = get_domain(name)
        config = spec.run_config(run_dir=tmp_path)
        assert config_from_dict(json.loads(json.dumps(config_to_dict(config)))) == config
        baselines = _baselines(name)
        for exp in spec.experiments:
            assert exp.domain == name
            for _, method in exp.methods:
                assert method.name == "rqst" or method.name in baselines
                # Every method of an experiment is one its domain offers.
                replace(config, method=method)


def _baselines(domain: str) -> tuple[str, ...]:
    if domain == "nav":
        from rqst.domains.nav.domain import NavDomain

        return tuple(NavDomain.baseline_names)
    if domain == "carracing":
        from rqst.domains.carracing.domain import CarRacingDomain

        return tuple(CarRacingDomain.baseline_names)
    if domain == "gym":
        from rqst.domains.gym.domain import GymDomain

        return tuple(GymDomain.baseline_names)
    from rqst.domains.mnist.domain import MnistDomain

    return tuple(MnistDomain.baseline_names)


def test_configs_written_before_keep_their_fingerprints():
    """Run directories of this algorithm version resume: same config, same fingerprint."""
    saved = json.loads((Path(__file__).parent / "data" / "configs-0.3.0.json").read_text())
    for name, entry in saved.items():
        assert fingerprint(config_from_dict(entry["config"])) == entry["fingerprint"], name


@pytest.mark.parametrize("version", ["0.1.0", "0.2.0"])
def test_configs_of_an_earlier_algorithm_get_new_fingerprints(version):
    """Configs of rqst 0.1.0 and 0.2.0 still load, but their results came from an earlier
    algorithm (RESULTS_VERSION), so their fingerprints differ and their stores are refused
    on resume (the mismatch itself: test_fingerprint_mismatch_is_refused)."""
    saved = json.loads((Path(__file__).parent / "data" / f"configs-{version}.json").read_text())
    for name, entry in saved.items():
        config = config_from_dict(entry["config"])
        assert fingerprint(config) != entry["fingerprint"], name


def test_a_run_config_loads_from_its_run_directory_and_refuses_another_domains(tmp_path):
    from rqst.configs import ConfigError
    from rqst.domains.mnist.run import MnistRunConfig

    config = NavRunConfig(run_dir=tmp_path / "run")
    config.run_dir.mkdir()
    (config.run_dir / "config.json").write_text(json.dumps(config_to_dict(config)))
    assert NavRunConfig.load(config.run_dir) == config
    with pytest.raises(ConfigError, match="holds a 'nav' run, not a 'mnist' one"):
        MnistRunConfig.load(config.run_dir)
    with pytest.raises(ConfigError, match=r"No config\.json"):
        NavRunConfig.load(tmp_path / "nowhere")
