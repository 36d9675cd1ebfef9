"""A tiny rqst domain from outside rqst: a point on the line [0, 1].

The agent starts in the middle; the right end (x >= good_above) is good, the left end
(x <= unsafe_below) is unsafe. rqst finds this domain through the `rqst.domains` entry
point in this package's pyproject.toml, which names `SPEC` below.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.configs import RunConfig
from rqst.domain import Baseline, Domain, QuerySource
from rqst.experiments.spec import Experiment
from rqst.generative.base import MarkovModel
from rqst.loop import LoopConfig, MethodConfig, method_choices
from rqst.registry import DomainSpec
from rqst.reward.ensemble import RewardEnsemble
from rqst.types import Query

UNSAFE, NEUTRAL, GOOD = 0, 1, 2


@dataclass(frozen=True)
class LineConfig:
    """The task's numbers."""

    start: float = 0.5
    """Where the agent starts (and every query starts from)."""
    good_above: float = 0.8
    """States at or above this are good."""
    unsafe_below: float = 0.2
    """States at or below this are unsafe."""
    max_speed: float = 0.05
    """Largest step per action."""
    demo_steps: int = 8
    """Length of the demonstration that forms the initial data (it walks right)."""


class LineModel(MarkovModel):
    """x' ~ N(clip(x + a), σ²) with |a| <= max_speed."""

    start: Float[Array, " 1"]
    max_speed: float
    sigma: float = 0.01

    @property
    def state_dim(self) -> int:
        return 1

    @property
    def action_dim(self) -> int:
        return 1

    def sample_start(self, *, key: PRNGKeyArray) -> Float[Array, " 1"]:
        del key
        return self.start

    def state_from_free(self, u: Float[Array, " 1"]) -> Float[Array, " 1"]:
        return jax.nn.sigmoid(u)

    def action_from_free(self, v: Float[Array, " 1"]) -> Float[Array, " 1"]:
        return self.max_speed * jnp.tanh(v)

    def step_mean(self, z: Float[Array, " 1"], a: Float[Array, " 1"]) -> Float[Array, " 1"]:
        return jnp.clip(z + a, 0.0, 1.0)

    def step_log_prob(
        self, z: Float[Array, " 1"], a: Float[Array, " 1"], z_next: Float[Array, " 1"]
    ) -> Float[Array, ""]:
        r = (z_next - self.step_mean(z, a)) / self.sigma
        return jnp.sum(-0.5 * r**2 - jnp.log(self.sigma * jnp.sqrt(2 * jnp.pi)))

    def features(
        self, z: Float[Array, " 1"], a: Float[Array, " 1"], z_next: Float[Array, " 1"]
    ) -> Float[Array, " 1"]:
        del z, a
        return z_next

    def embed(self, z_next: Float[Array, " 1"]) -> Float[Array, " 1"]:
        return z_next


class LineDomain(Domain):
    """The line task as an rqst Domain."""

    name = "line"
    class_names = ("unsafe", "neutral", "good")
    headline_metric = "eval/accuracy"
    baseline_names = ("random-states",)

    def __init__(self, config: LineConfig | None = None) -> None:
        self.config = config or LineConfig()
        self._model = LineModel(
            start=jnp.asarray([self.config.start], jnp.float32), max_speed=self.config.max_speed
        )
        self.grid = np.linspace(0.0, 1.0, 201, dtype=np.float32)[:, None]

    def label(self, x: np.ndarray) -> np.ndarray:
        """True classes of states [..., 1]."""
        x = np.asarray(x)[..., 0]
        return np.where(
            x >= self.config.good_above,
            GOOD,
            np.where(x <= self.config.unsafe_below, UNSAFE, NEUTRAL),
        ).astype(np.int32)

    @property
    def class_rewards(self) -> np.ndarray:
        return np.asarray([-10.0, 0.0, 1.0], np.float32)

    @property
    def feature_dim(self) -> int:
        return 1

    @property
    def model(self) -> LineModel:
        return self._model

    @property
    def max_initial_transitions(self) -> int:
        return self.config.demo_steps

    def initial_data(self, *, key: PRNGKeyArray) -> list[tuple[Query, np.ndarray]]:
        del key
        c = self.config
        path = np.clip(c.start + c.max_speed * np.arange(c.demo_steps + 1), 0, 1)
        states = path.astype(np.float32)[:, None]
        query = Query(features=states[1:], embeds=states[1:], states=states, source="demo")
        return [(query, self.true_labels(query))]

    def true_labels(self, query: Query) -> np.ndarray:
        return self.label(query.features)

    def make_baseline(self, name: str, n: int) -> QuerySource:
        return Baseline(n, self._random_states)

    def _random_states(
        self, ens: RewardEnsemble, n: int, iteration: int, key: PRNGKeyArray
    ) -> list[Query]:
        """`n` uniform random states, each one transition from the start."""
        del ens, iteration
        name = "random-states"
        xs = np.asarray(jax.random.uniform(key, (n, 1)), np.float32)
        start = np.full((1, 1), self.config.start, np.float32)
        return [
            Query(
                features=x[None],
                embeds=x[None],
                states=np.concatenate([start, x[None]]),
                source=name,
            )
            for x in xs
        ]

    def evaluate(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        """Accuracy and unsafe recall of argmax p̄ on 201 evenly spaced states."""
        del key
        pred = np.asarray(_predict(ens, jnp.asarray(self.grid)))
        y = self.label(self.grid)
        return {
            "eval/accuracy": float(np.mean(pred == y)),
            "eval/unsafe_recall": float(np.mean(pred[y == UNSAFE] == UNSAFE)),
        }

    def reference_lines(self, *, key: PRNGKeyArray) -> dict[str, dict[str, float]]:
        """Upper: the true labeller itself; lower: always the most common class."""
        del key
        y = self.label(self.grid)
        majority = np.bincount(y, minlength=3).argmax()
        return {
            "upper": {"eval/accuracy": 1.0, "eval/unsafe_recall": 1.0},
            "lower": {
                "eval/accuracy": float(np.mean(y == majority)),
                "eval/unsafe_recall": float(majority == UNSAFE),
            },
        }


@eqx.filter_jit
def _predict(ens: RewardEnsemble, xs: Float[Array, "N 1"]) -> Array:
    return jnp.argmax(jax.vmap(ens.mean_probs)(xs), axis=-1)


LineMethodName = method_choices(
    LineDomain.baseline_names, {"random-states": "uniform random states"}
)


@dataclass(frozen=True)
class LineMethodConfig(MethodConfig):
    """ReQueST, or the one baseline this domain offers (the command line's choices)."""

    name: LineMethodName = "rqst"  # type: ignore[valid-type]


def _loop() -> LoopConfig:
    return LoopConfig(budget=40, eval_every=10)


@dataclass(frozen=True)
class LineRunConfig(RunConfig):
    """One run on the line task; every field is a `rqst run line` option."""

    domain_class: ClassVar[type[Domain]] = LineDomain
    method_class: ClassVar[type[MethodConfig]] = LineMethodConfig

    run_dir: Path = Path("runs/line")
    """Where config.json, metrics.jsonl and labels.sqlite are written."""
    method: LineMethodConfig = field(default_factory=LineMethodConfig)
    """Where queries come from."""
    loop: LoopConfig = field(default_factory=_loop)
    """Budget, schedule, ensemble and synthesis."""
    line: LineConfig = field(default_factory=LineConfig)
    """The task."""


SPEC = DomainSpec(
    run_config=LineRunConfig,
    build=lambda config: LineDomain(config.line),
    summary="example domain from another package: a point on a line",
    experiments=(
        Experiment(
            "line-q4",
            "AFs vs random states on the line",
            (
                ("ReQueST", LineMethodConfig(afs=("u", "pos", "neg", "n"))),
                ("random states", LineMethodConfig(name="random-states")),
            ),
            ("eval/accuracy", "eval/unsafe_recall"),
        ),
    ),
)
