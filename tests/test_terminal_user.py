"""The terminal user: answers parsed, typos asked again, abstentions kept."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rqst.loop import SimulatedUser
from rqst.types import ABSTAIN, EQUAL, PREFER_A, PREFER_B, Pair, Query
from rqst.users.terminal import InputEnded, TerminalUser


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
    from rqst.configs import fingerprint
    from rqst.domains.nav.domain import NavDomain
    from rqst.runner import build_user
    from tests.conftest import tiny_nav_config

    config = tiny_nav_config(tmp_path)
    domain = NavDomain(config.nav, config.evaluation)
    assert isinstance(build_user(config, domain), SimulatedUser)
    human = replace(config, user="terminal")
    terminal = build_user(human, domain)
    assert isinstance(terminal, TerminalUser)
    assert terminal.describe_pair(_pair(1)).startswith("side A:\n  transition 1 of 1: reaches")
    assert fingerprint(human) == fingerprint(config)


def _pair(n: int) -> Pair:
    return Pair(_query(n), replace(_query(n), states=_query(n).states[::-1].copy()), source="u")


def test_a_comparison_is_answered_by_one_key_and_a_typo_is_asked_again():
    answers = iter(["A", "zzz", "b", "=", "e", "Equal", "?", "can't tell", "x"])
    said: list[str] = []
    user = TerminalUser(("unsafe", "neutral", "good"), ask=lambda _: next(answers), say=said.append)
    got = user.compare([_pair(2) for _ in range(7)])
    assert got == [PREFER_A, PREFER_B, EQUAL, EQUAL, EQUAL, ABSTAIN, ABSTAIN]
    typo = [line for line in said if "not understood" in line]
    assert len(typo) == 1 and "a (A is better)" in typo[0] and "? (can't tell)" in typo[0]
    shown = "\n".join(said)
    assert "comparison 1 (from u)" in shown and "side A:" in shown and "side B:" in shown
    assert "transition 2: (0.400, 0.600) -> (0.000, 0.200)" in shown  # B is A reversed


def test_a_comparison_is_shown_by_the_domains_description():
    user = TerminalUser(
        ("unsafe", "neutral", "good"),
        describe_pair=lambda pair: f"two paths from {pair.source}",
        ask=lambda _: "b",
        say=(said := []).append,
        first=3,
        total=10,
    )
    assert user.compare([_pair(1)]) == [PREFER_B]
    assert "  two paths from u" in said and any("comparison 4 of 10" in x for x in said)
    assert said[-1] == "  answered: B"


def test_input_ending_at_a_comparison_stops_the_run_as_at_ctrl_c():
    def ask(_: str) -> str:
        raise EOFError

    user = TerminalUser(("unsafe", "neutral", "good"), ask=ask, say=lambda _: None)
    with pytest.raises(InputEnded):
        user.compare([_pair(1)])
