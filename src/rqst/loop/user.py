"""Who labels: the `User` base class and its hooks, `Undo`, and the simulated user (the
domain's true labeller)."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from rqst.domain import Domain
from rqst.errors import ConfigError
from rqst.loop.labeller import Comparer, Labeller, LabellerConfig, make_comparer
from rqst.reward.ensemble import RewardEnsemble
from rqst.types import LabelledSet, Pair, Query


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

    def compare(self, pairs: Sequence[Pair]) -> list[int]:
        """The answer to each pair, in order: PREFER_A, PREFER_B, EQUAL or ABSTAIN
        (`rqst.types`). Default: this user cannot compare.

        Raises:
            ConfigError: this kind of user answers labels only.
        """
        del pairs
        raise ConfigError(
            f"The {answerer(self)!r} user labels transitions but cannot compare two "
            "trajectories; use --method.feedback labels, or a user that compares."
        )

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
    """A user that answers with the domain's ground-truth labeller, or (with a
    `LabellerConfig` that is not perfect) like a person: sometimes wrongly, and "can't
    tell" far from real states (:mod:`rqst.loop.labeller`).

    Args:
        domain: whose true labels are the answers' basis.
        labeller: the noise and abstention (None: the true labeller).
        seed: mixed into the labeller's draws (the run's seed).
    """

    name = "simulated"

    def __init__(
        self, domain: Domain, labeller: LabellerConfig | None = None, seed: int = 0
    ) -> None:
        self.domain = domain
        self.labeller = None
        self.config = labeller or LabellerConfig()
        self.seed = seed
        self._comparer: Comparer | None = None
        if labeller is not None and not labeller.perfect:
            real = domain.real_embeds() if labeller.abstain_distance else None
            self.labeller = Labeller(labeller, domain.class_rewards, real, seed)

    def compare(self, pairs: Sequence[Pair]) -> list[int]:
        """Each pair answered on its sides' true returns (the domain's true labels times
        R_c), with the labeller's noise (:class:`~rqst.loop.labeller.Comparer`)."""
        if self._comparer is None:
            real = self.domain.real_embeds() if self.config.abstain_distance else None
            self._comparer = make_comparer(self.config, self.domain.class_rewards, real, self.seed)
        true = self.domain.true_labels
        return [self._comparer.compare(p, true(p.a), true(p.b)) for p in pairs]

    def label(self, queries: Sequence[Query]) -> list[np.ndarray]:
        true = [self.domain.true_labels(q) for q in queries]
        if self.labeller is None:
            return true
        return [self.labeller.answer(q, t) for q, t in zip(queries, true, strict=True)]
