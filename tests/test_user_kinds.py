"""The table of user kinds (`--user`): rqst's three, a kind a researcher registers, and a
kind an installed package adds through the `rqst.users` entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from rqst.cli import main
from rqst.configs import ConfigError, config_from_dict, config_to_dict, fingerprint
from rqst.domains.nav.run import NavRunConfig
from rqst.loop import SimulatedUser, User
from rqst.runner import build_user, execute
from rqst.store import LabelStore
from rqst.users import (
    UserKind,
    UserKindError,
    get_user_kind,
    register_user_kind,
    unregister_user_kind,
    user_kind_names,
)
from rqst.users.registry import BUILTIN
from tests.conftest import install_entry_points


class Constant(User):
    name = "constant"  # who answered, as the label store records it

    def label(self, queries):
        return [np.zeros(q.length, np.int32) for q in queries]


class Ones(User):
    def label(self, queries):
        return [np.ones(q.length, np.int32) for q in queries]


CONSTANT = UserKind("class 0, always", lambda config, domain, store: Constant())


@pytest.fixture
def constant_kind():
    """The `constant` kind, registered for one test and removed after it."""
    register_user_kind("constant", CONSTANT)
    try:
        yield CONSTANT
    finally:
        unregister_user_kind("constant")


def test_the_table_holds_rqst_own_three_kinds():
    assert user_kind_names() == ["simulated", "terminal", "web"]
    assert all(get_user_kind(name).summary for name in user_kind_names())


def test_listing_kinds_imports_neither_the_web_app_nor_the_terminal_prompt():
    code = (
        "import sys; from rqst.users import user_kind_names; user_kind_names(); "
        "print(sorted(m for m in ('rqst.users.web', 'rqst.users.terminal', 'uvicorn', "
        "'starlette') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_an_unknown_user_is_refused_naming_the_kinds(tmp_path, capsys):
    kinds = r"\['simulated', 'terminal', 'web'\]"
    with pytest.raises(ConfigError, match=rf"Unknown user 'robot'; choose one of {kinds}"):
        NavRunConfig(user="robot")
    data = config_to_dict(NavRunConfig())
    with pytest.raises(ConfigError, match=rf"choose one of {kinds}"):
        config_from_dict({**data, "user": "robot"})
    # From the command line, before anything is written.
    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit):
        main(["run", "nav", "--user", "robot", "--run-dir", str(run_dir)])
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert "Unknown user 'robot'; choose one of ['simulated', 'terminal', 'web']" in err
    assert not run_dir.exists()


def test_the_user_field_keeps_fingerprints_and_stored_configs():
    """`user` stays outside the fingerprint: a config.json of either kind loads as it was
    written and fingerprints as the default config does."""
    config = NavRunConfig()
    for user in ("simulated", "terminal", "web"):
        data = json.loads(json.dumps(config_to_dict(replace(config, user=user))))
        loaded = config_from_dict(data)
        assert loaded.user == user
        assert fingerprint(loaded) == fingerprint(config)


def test_a_kind_is_registered_once_and_removed_after(constant_kind):
    assert user_kind_names() == ["constant", "simulated", "terminal", "web"]
    for name in ("constant", "web"):
        with pytest.raises(ValueError, match=f"a user kind '{name}' exists already"):
            register_user_kind(name, constant_kind)
    with pytest.raises(TypeError, match="must be a UserKind"):
        register_user_kind("other", Constant)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="was not registered"):
        unregister_user_kind("web")


def test_a_registered_kind_labels_a_run_through_the_runner(constant_kind, tiny_config):
    """The README's recipe, "Add a kind of user": a kind registered in the process is
    `user="constant"` (`--user constant`), and its answers are the run's labels."""
    config = replace(tiny_config, user="constant")
    assert fingerprint(config) == fingerprint(tiny_config)
    result = execute(config)
    assert result.records[-1]["n_queries"] == 8
    store = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config))
    asked = [(it, slot, labels) for it, slot, _, labels in store.records() if it >= 0]
    assert sum(len(labels) for _, _, labels in asked) == 8
    assert all(np.all(labels == 0) for _, _, labels in asked)
    answerers = store.answerers()
    assert {answerers[it, slot] for it, slot, _ in asked} == {"constant"}
    # The command line offers it too, to resume by (the finished run adds nothing).
    assert main(["run", "--resume", str(config.run_dir), "--user", "constant"]) == 0


def test_rqst_own_kinds_are_the_users_they_name(tiny_config):
    from rqst.domains.nav.domain import NavDomain
    from rqst.users.terminal import TerminalUser

    domain = NavDomain(tiny_config.nav, tiny_config.evaluation)
    assert type(build_user(tiny_config, domain)) is SimulatedUser
    assert isinstance(build_user(replace(tiny_config, user="terminal"), domain), TerminalUser)
    assert BUILTIN.keys() == {"simulated", "terminal", "web"}


ENTRY_KIND = UserKind("a package's kind", lambda config, domain, store: Ones())


@pytest.fixture
def installed_kinds(tmp_path, monkeypatch):
    """A package declaring two kinds in the `rqst.users` group, as pip installs it: one
    that loads and one whose module is missing."""
    install_entry_points(
        tmp_path / "site",
        monkeypatch,
        "rqst-ones",
        "[rqst.users]\nones = tests.test_user_kinds:ENTRY_KIND\nbroken = rqst_nowhere:KIND\n",
    )


def test_a_package_adds_a_kind_through_the_entry_point(installed_kinds, tiny_config):
    from rqst.domains.nav.domain import NavDomain

    assert user_kind_names() == ["broken", "ones", "simulated", "terminal", "web"]
    assert get_user_kind("ones").summary == "a package's kind"
    domain = NavDomain(tiny_config.nav, tiny_config.evaluation)
    assert isinstance(build_user(replace(tiny_config, user="ones"), domain), Ones)
    with pytest.raises(UserKindError, match=r"'broken' \(entry point .*\) failed to load"):
        get_user_kind("broken")
    with pytest.raises(ValueError, match="exists already"):
        register_user_kind("ones", CONSTANT)
