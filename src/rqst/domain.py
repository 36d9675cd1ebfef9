"""The Domain interface: everything domain-specific that the loop plugs in, and what a
domain declares about itself once (its name, classes, metrics), for every layer to read."""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, cast

import numpy as np
from jaxtyping import PRNGKeyArray

from rqst.errors import ConfigError, RqstError
from rqst.figures import metric_curve_png, text_png
from rqst.generative.base import GenerativeModel
from rqst.reward.ensemble import RewardEnsemble
from rqst.types import ABSTAIN, LabelledSet, PaddedPairs, PaddedSet, Pair, Query


@dataclass
class LearnerState:
    """What a QuerySource may look at when proposing.

    The loop replaces `data` after each query is labelled, so a source that reads it
    when proposing its next query sees every label given so far, this iteration's too.
    """

    ensemble: RewardEnsemble
    data: PaddedSet
    iteration: int
    pairs: PaddedPairs | None = None
    """Every comparison so far (None in a run of labels alone)."""


class QuerySource(abc.ABC):
    """Proposes the queries of one iteration, one at a time."""

    @abc.abstractmethod
    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query | Pair]:
        """Yields this iteration's queries (a :class:`Pair` is a comparison); each is
        answered and added to `state.data` (or `state.pairs`) before the next is asked for."""

    def warm_up(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """Compiles what the first proposal will need, while a person waits for the first
        fit anyway (the loop calls it only for a user that asks to `work_ahead`); the
        results are discarded. Default: nothing to compile ahead."""
        del state, key


class Baseline(QuerySource):
    """A baseline that keeps nothing between iterations: each iteration's queries are
    `draw(ensemble, n, iteration, key)`."""

    def __init__(
        self, n: int, draw: Callable[[RewardEnsemble, int, int, PRNGKeyArray], list[Query]]
    ) -> None:
        self.n, self.draw = n, draw

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query]:
        yield from self.draw(state.ensemble, self.n, state.iteration, key)


class NoFeaturesError(RqstError, NotImplementedError):
    """A domain that cannot make reward-model inputs of the observations it was given."""


class Domain(abc.ABC):
    """A task: its generative model, true labeller, baselines and metrics.

    The loop, the synthesiser, the ensemble and the agent know nothing about any domain;
    they see only this interface.
    """

    name: ClassVar[str]
    class_names: ClassVar[tuple[str, ...]]
    headline_metric: ClassVar[str]
    """The metric plotted against queries for Q1 (e.g. `eval/test_success`)."""
    class_meanings: ClassVar[Mapping[str, str]] = {}
    """What each class means in this task, one line per class name (shown to a person
    labelling in the browser); empty: the names alone."""
    default_lams: ClassVar[Mapping[str, float]] = {}
    """λ per AF name when a method gives none (`MethodConfig.resolve`); absent names get 0."""
    metric_names: ClassVar[Mapping[str, str]] = {}
    """Readable names of this domain's own metrics, for figures (others: from the key)."""
    embed_scale: ClassVar[float] = 1.0
    """A distance in state-embedding space at which two states differ (the length scale
    of a diverse round's repulsion and of J_v; `MethodConfig.scale` overrides it)."""
    progress_metrics: ClassVar[tuple[str, ...]] = ()
    """Metrics the progress line shows after the headline one (e.g. `eval/unsafe_recall`)."""
    no_comparisons: ClassVar[str] = ""
    """Why a person cannot compare two of this domain's trajectories (empty: they can),
    the message a run with `--method.feedback comparisons` or `both` is refused with."""

    @property
    def n_classes(self) -> int:
        """C, the number of label classes."""
        return len(self.class_names)

    @property
    @abc.abstractmethod
    def class_rewards(self) -> np.ndarray:
        """R_c per class ([C]; zeros where rewards mean nothing, as in classification)."""

    @property
    @abc.abstractmethod
    def feature_dim(self) -> int:
        """Size of the reward model's input."""

    @property
    @abc.abstractmethod
    def model(self) -> GenerativeModel:
        """The (fitted) generative model that queries are synthesised through."""

    @abc.abstractmethod
    def initial_data(self, *, key: PRNGKeyArray) -> list[tuple[Query, np.ndarray]]:
        """The initial labelled set D (e.g. a demonstration) as (query, labels) pairs."""

    @abc.abstractmethod
    def true_labels(self, query: Query) -> np.ndarray:
        """The simulated user's labels for a query ([T] class indices).

        This is where a domain declares its simulated user: `--user simulated` answers
        with it (through `rqst.loop.SimulatedUser`, which adds `--labeller`'s noise and
        abstention), and the initial data are labelled by it. A domain whose user is a
        model standing in for a person keeps that model beside it, in its `user.py`.
        """

    def agent_visits(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> np.ndarray | None:
        """Embeddings [K, e] (K fixed) of states the current agent would visit planning on
        `ens`, imagined in the model, never acted out (for J_v); None: no agent here."""
        del ens, key
        return None

    def real_embeds(self) -> np.ndarray | None:
        """Embeddings of real states [N, e] (what exists: real images, real frames), for a
        simulated person who cannot tell what a query far from all of them shows
        (`LabellerConfig.abstain_distance`). None: every state the model can make is real."""
        return None

    def baseline_source(self, name: str, n: int) -> QuerySource:
        """A new source of the named baseline, `n` queries an iteration, for one run.

        Raises:
            ValueError: `name` is none of `baseline_names`.
        """
        if name not in self.baseline_names:
            raise ConfigError(
                f"Domain {self.name!r} has no baseline {name!r}; "
                f"choose one of {list(self.baseline_names)}."
            )
        return self.make_baseline(name, n)

    @abc.abstractmethod
    def make_baseline(self, name: str, n: int) -> QuerySource:
        """A new source of baseline `name` (one of `baseline_names`): what it keeps
        between iterations (e.g. a rollout reused for several) is its own.
        :class:`Baseline` makes one of a function."""

    def baseline_queries(
        self, name: str, ens: RewardEnsemble, n: int, iteration: int, *, key: PRNGKeyArray
    ) -> list[Query]:
        """The queries a fresh source of the named baseline proposes at `iteration` (for
        looking at a baseline outside a run)."""
        source = self.baseline_source(name, n)
        no_labels = cast(PaddedSet, None)  # a baseline reads no labels
        out = list(source.propose(LearnerState(ens, no_labels, iteration), key=key))
        return [q for q in out if isinstance(q, Query)]

    baseline_names: ClassVar[Sequence[str]]

    baseline_length: int = 1
    """Transitions per baseline query (a domain whose baselines label segments of real
    episodes sets its segment length)."""

    @abc.abstractmethod
    def evaluate(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        """Metrics of the reward model and its agent, keys like `eval/test_success`."""

    @abc.abstractmethod
    def reference_lines(self, *, key: PRNGKeyArray) -> dict[str, dict[str, float]]:
        """Metrics of the upper bound (offline reward model) and lower bound (random policy)."""

    def capacity(self, budget: int) -> int:
        """Static size of the padded labelled set: the initial data plus the whole budget.

        The budget is a multiple of the query length (LoopConfig checks), so it fits exactly.
        """
        return self.max_initial_transitions + budget

    @property
    @abc.abstractmethod
    def max_initial_transitions(self) -> int:
        """An upper bound on the size of the initial labelled set."""

    def describe_transition(self, query: Query, t: int, *, hints: bool = True) -> str:
        """Transition t of a query as text, for a person labelling at a terminal.

        Args:
            hints: also show what the task knows that helps judge it (e.g. where nav's
                goal and trap are); False shows the query alone.
        """
        del hints
        return describe_states(query, t)

    def render_transition(self, query: Query, t: int, *, hints: bool = True) -> bytes:
        """Transition t of a query as a PNG image, for a person labelling in a browser
        (`--user web`). Default: `describe_transition`'s text, drawn.

        Args:
            hints: as for `describe_transition`.
        """
        return text_png(self.describe_transition(query, t, hints=hints))

    def describe_pair(self, pair: Pair, *, hints: bool = True) -> str:
        """A comparison as text, for a person at a terminal: each side's transitions
        (`describe_transition`), A's then B's."""
        lines = []
        for side, query in (("A", pair.a), ("B", pair.b)):
            lines.append(f"side {side}:")
            lines += [
                "  " + self.describe_transition(query, t, hints=hints).replace("\n", "\n  ")
                for t in range(query.length)
            ]
        return "\n".join(lines)

    def render_pair(self, pair: Pair, *, hints: bool = True) -> bytes | None:
        """A comparison as one PNG (e.g. nav's two paths on one map), or None: the browser
        then shows the two sides' transitions (`render_transition`) side by side, in step.

        Args:
            hints: as for `render_transition`.
        """
        del pair, hints
        return None

    def pair_baseline_source(self, name: str, n: int, steps: int) -> QuerySource:
        """A new source of baseline `name` in comparison form: `n` pairs an iteration of
        its real rollouts' segments of `steps` transitions (Christiano et al., 2017), for
        one run.

        Raises:
            ConfigError: the domain has no comparison form of `name`.
        """
        raise ConfigError(
            f"Domain {self.name!r} has no comparison form of the baseline {name!r}; use "
            "--method.feedback labels with it, or --method.name rqst."
        )
        del n, steps

    def ranking_set(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Held-out real trajectories to score a reward model's ranking on: features
        [K, T, d] and true returns [K] (fixed for the domain's config); None: none here."""
        return None

    def render_model(
        self,
        ens: RewardEnsemble,
        data: LabelledSet,
        records: Sequence[dict[str, Any]],
        *,
        hints: bool = True,
    ) -> bytes | None:
        """The model's current view as a PNG, shown beside the query in the browser
        (`--user web`), or None for none. Default: the headline metric against labelled
        queries so far, from the run's evaluation records.

        Args:
            ens: R̂ as just refitted; data: every label so far; records: the evaluations.
            hints: as for `render_transition` (False: show nothing of the objective).
        """
        del ens, data, hints
        return metric_curve_png(records, [self.headline_metric], names=self.metric_names)

    def label_keys(self) -> dict[str, int]:
        """Keyboard keys of the browser's labelling page → class index (ABSTAIN: can't
        tell). Default: digits, unique initials, and `a` or `?` to abstain."""
        return default_keys(self.class_names)

    def observation_features(
        self, observations: np.ndarray, actions: np.ndarray | None = None
    ) -> np.ndarray:
        """The reward model's inputs of real observations of this task, so R̂ can score
        states that no query showed (`rqst.load_run(...).features`).

        Args:
            observations: what the task's env shows, one per state ([N, ...]). A domain
                whose inputs depend on what came before (Car Racing's LSTM state) takes
                one episode: its T + 1 observations.
            actions: for such a domain, the episode's T actions between them.

        Returns:
            [N, d] features (one per transition into each observation; [T, d] for an
            episode).

        Raises:
            NoFeaturesError: the domain has no such map (the default).
        """
        del observations, actions
        raise NoFeaturesError(
            f"The {self.name!r} domain does not make reward-model features of observations; "
            f"score features of dimension {self.feature_dim} directly."
        )

    def describe(self) -> dict[str, Any]:
        """A JSON-able description for logs."""
        return {"domain": self.name, "classes": list(self.class_names)}


def describe_states(query: Query, t: int) -> str:
    """`s_t → s_{t+1}` as numbers (states hold T + 1 rows for T transitions)."""
    states = np.asarray(query.states)

    def fmt(x: np.ndarray) -> str:
        return "(" + ", ".join(f"{v:.3f}" for v in np.ravel(x)[:8]) + ")"

    if states.shape[0] == query.length + 1:
        return f"transition {t + 1}: {fmt(states[t])} -> {fmt(states[t + 1])}"
    return f"state {t + 1}: {fmt(states[t])}"


def default_keys(class_names: Sequence[str]) -> dict[str, int]:
    """Digits for every class, unique initials too, and `a` / `?` to abstain."""
    keys = {str(i): i for i in range(min(len(class_names), 10))}
    initials = [n[0].lower() for n in class_names]
    for i, letter in enumerate(initials):
        if initials.count(letter) == 1 and letter not in ("a", "?") and letter not in keys:
            keys[letter] = i
    keys["a"] = keys["?"] = ABSTAIN
    return keys
