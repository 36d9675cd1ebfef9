"""Who labels: the `User` base class and its hooks, `Undo`, and the simulated user (the
domain's true labeller)."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from rqst.domain import Domain
from rqst.reward.ensemble import RewardEnsemble
from rqst.types import LabelledSet, Query


class User(abc.ABC):
    """Labels queries: one class index (or -1, abstain) per transition.

    A subclass implements `label`; the hooks let a user that answers from elsewhere (a
    browser) follow the loop, and do nothing by default.
    """

    name: ClassVar[str] = ""
    """Who answers, as the label store records it (`simulated`, `terminal`, `web`);
    empty: the class's name."""
    work_ahead: ClassVar[bool] = False
    """Asks the loop to compile and synthesise what it can on a thread while this user
    answers (a person at a browser waits for each query; a program does not)."""

    @abc.abstractmethod
    def label(self, queries: Sequence[Query]) -> list[np.ndarray]:
        """The labels of each query, in order."""

    def stored(self) -> None:
        """The last answer is stored durably (a browser confirms it to the person only
        now). Default: nothing to confirm."""
        return None

    def refitted(self, ens: RewardEnsemble, data: LabelledSet, records: list[dict]) -> None:
        """R̂ was refitted on every label so far (`records`: the evaluations); answers given
        before it can no longer be undone."""
        del ens, data, records

    def close(self, finished: bool = True) -> None:
        """The run is over (`finished`: its results are written) or stopped: release what
        the user holds (a web server, which tells its page which). Default: nothing held."""
        del finished


class Undo(Exception):
    """Raised by a user's `label` to take back its last answer of this iteration (the
    refit has not used it yet): the loop moves those labels to the store's `retracted`
    table and replays the iteration, so the same query is asked again."""


def answerer(user: User) -> str:
    """Who a user is, as the label store records it: its `name`, else its class's name."""
    return user.name or type(user).__name__


class SimulatedUser(User):
    """A user that answers with the domain's ground-truth labeller."""

    name = "simulated"

    def __init__(self, domain: Domain) -> None:
        self.domain = domain

    def label(self, queries: Sequence[Query]) -> list[np.ndarray]:
        return [self.domain.true_labels(q) for q in queries]
