"""The terminal user: answers parsed, typos asked again, abstentions kept."""

from __future__ import annotations

import numpy as np

from rqst.loop import SimulatedUser
from rqst.types import ABSTAIN, Query
from rqst.users.terminal import TerminalUser


def _query(n: int) -> Query:
    states = np.linspace(0, 1, 2 * (n + 1), dtype=np.float32).reshape(n + 1, 2)
    return Query(features=states[1:], embeds=states[1:], states=states, source="u")


def test_answers_by_name_letter_index_and_abstain():
    answers = iter(["good", "U", "1", "a", "zzz", "n"])
    said = []
    user = TerminalUser(("unsafe", "neutral", "good"), ask=lambda _: next(answers), say=said.append)
    labels = user.label([_query(2), _query(3)])
    np.testing.assert_array_equal(labels[0], [2, 0])
    np.testing.assert_array_equal(labels[1], [1, ABSTAIN, 1])
    assert any("not understood" in line for line in said)
    assert any("transition 1: (0.000, 0.200) -> (0.400, 0.600)" in line for line in said)


def test_ambiguous_initials_are_not_guessed():
    user = TerminalUser(("good", "great", "bad"), ask=lambda _: "g", say=lambda _: None)
    assert user.parse("g") is None
    assert user.parse("b") == 2
    assert user.parse("great") == 1


def test_run_config_chooses_the_user(tmp_path):
    from dataclasses import replace

    from rqst.configs import fingerprint
    from rqst.domains.nav.domain import NavDomain
    from rqst.runner import build_user
    from tests.conftest import tiny_nav_config

    config = tiny_nav_config(tmp_path)
    domain = NavDomain(config.nav, config.evaluation)
    assert isinstance(build_user(config, domain), SimulatedUser)
    human = replace(config, user="terminal")
    assert isinstance(build_user(human, domain), TerminalUser)
    assert fingerprint(human) == fingerprint(config)
