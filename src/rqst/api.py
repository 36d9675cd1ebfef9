"""A finished run, loaded to use what it learnt: `rqst.load_run(RUN_DIR)` gives its config,
records, labelled set and its reward model R̂ (`reward.eqx`), which scores new states with
numpy arrays in and out, and the domain to turn real observations into R̂'s inputs."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rqst.acquisition import disagreements
from rqst.configs import RunConfig, load_config_file
from rqst.domain import Domain
from rqst.generative.checkpoint import CheckpointError
from rqst.results import read_metrics
from rqst.reward.checkpoint import load_ensemble
from rqst.reward.ensemble import RewardEnsemble
from rqst.runner import REWARD_FILE, build_domain, is_complete, reward_fix, stored_labels
from rqst.types import LabelledSet


@eqx.filter_jit
def _scores(
    ens: RewardEnsemble, x: Float[Array, "N d"], class_rewards: Float[Array, " C"]
) -> dict[str, Array]:
    return {
        "probs": jax.vmap(ens.mean_probs)(x),
        "reward": jax.vmap(lambda xi: ens.planning_reward(xi, class_rewards))(x),
        "balanced_reward": jax.vmap(lambda xi: ens.reward(xi, class_rewards))(x),
        "uncertainty": disagreements(ens, x),
    }


class RewardModel:
    """A run's fitted reward model: m classifiers p_i(c | x) of the outcome classes.

    Every method takes features of shape [N, d] or [d] (numpy or anything array-like;
    `Run.features` makes them of observations) and returns numpy arrays, [N, ...] or,
    for one input, without the leading axis.

    Args:
        ensemble: the fitted ensemble.
        class_names: the classes, in the order of `probs`' last axis.
        class_rewards: R_c per class, as the run had them.
    """

    def __init__(
        self, ensemble: RewardEnsemble, class_names: tuple[str, ...], class_rewards: np.ndarray
    ) -> None:
        self.ensemble = ensemble
        self.class_names = tuple(class_names)
        self.class_rewards = np.asarray(class_rewards, np.float32)
        self.feature_dim = int(ensemble.members.layers[0].weight.shape[-1])

    def _score(self, features: Any, what: str) -> np.ndarray:
        x = np.asarray(features, np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.feature_dim:
            raise ValueError(
                f"features must be [N, {self.feature_dim}] or [{self.feature_dim}], got {x.shape}."
            )
        batch = x if x.ndim == 2 else x[None]
        rewards = jnp.asarray(self.class_rewards)
        out = np.asarray(_scores(self.ensemble, jnp.asarray(batch), rewards)[what])
        return out if x.ndim == 2 else out[0]

    def probs(self, features: Any) -> np.ndarray:
        """p̄(c | x), the members' mean class probabilities ([N, C]), as the run's
        classification metrics read them (class-balanced: equal class priors)."""
        return self._score(features, "probs")

    def reward(self, features: Any, *, balanced: bool = False) -> np.ndarray:
        """R̂(x) = Σ_c p(c | x) R_c at the run's class rewards ([N]): the reward the run's
        agent planned on (the posterior under the labelled data's class frequencies);
        `balanced=True`: Σ_c p̄(c | x) R_c of `probs`, what J_+ and J_- read."""
        return self._score(features, "balanced_reward" if balanced else "reward")

    def uncertainty(self, features: Any) -> np.ndarray:
        """The members' disagreement at each input ([N]): (1/m) Σ_i KL(p_i ‖ p̄), the
        quantity J_u sums over a query (Eq. 2); 0 where they agree."""
        return self._score(features, "uncertainty")


@dataclass
class Run:
    """A finished run, as :func:`load_run` reads it.

    Attributes:
        run_dir: its directory.
        config: its run config (config.json).
        metrics: its evaluation records (metrics.jsonl), by labelled queries.
        labels: the labelled set it ended with (labels.npz): features, embeds, labels
            (-1: an abstention) and the trajectory of each transition.
        reward_model: its final reward model (reward.eqx).
        meta: reward.eqx's metadata (n_queries, the evaluation key, the ensemble's shape).
    """

    run_dir: Path
    config: RunConfig
    metrics: list[dict[str, Any]]
    labels: LabelledSet
    reward_model: RewardModel
    meta: dict[str, Any]
    _domain: Domain | None = field(default=None, init=False, repr=False, compare=False)

    def domain(self) -> Domain:
        """The run's domain, built from its config once (data and cached models loaded:
        MNIST's VAE and Car Racing's world model are read from their caches).

        Raises:
            CheckpointError: the domain's features are not the reward model's input.
        """
        if self._domain is None:
            domain = build_domain(self.config)
            if domain.feature_dim != self.reward_model.feature_dim:
                raise CheckpointError(
                    f"{self.run_dir / REWARD_FILE} takes features of dimension "
                    f"{self.reward_model.feature_dim}, the run's domain makes "
                    f"{domain.feature_dim}; {reward_fix(self.run_dir)}."
                )
            self._domain = domain
        return self._domain

    def features(self, observations: Any, actions: Any = None) -> np.ndarray:
        """R̂'s inputs of real observations (`Domain.observation_features`): nav, positions
        [N, 2]; MNIST, images [N, 784] or [N, 28, 28]; Car Racing, one episode's frames
        [T + 1, 64, 64, 3] with its actions [T, 3] (a frame alone has no features: they
        hold the world model's memory of the episode)."""
        domain = self.domain()
        actions = None if actions is None else np.asarray(actions)
        return domain.observation_features(np.asarray(observations), actions)

    @property
    def final(self) -> dict[str, Any]:
        """The final evaluation record (the one `reward_model` was scored in)."""
        return self.metrics[-1]

    def evaluate(self) -> dict[str, float]:
        """Reruns the final evaluation of `reward_model` with its stored key; on the same
        software and machine its metrics equal the final record's `eval/` ones."""
        key = jax.random.wrap_key_data(jnp.asarray(self.meta["eval_key"], jnp.uint32))
        return self.domain().evaluate(self.reward_model.ensemble, key=key)


def load_run(run_dir: str | Path) -> Run:
    """Loads a finished run from its directory.

    Raises:
        ConfigError: no valid config.json there.
        CheckpointError: the run is unfinished, or its reward.eqx is missing (a run finished
            by an earlier rqst), damaged or of another shape; the message names the file
            and the fix.
    """
    run_dir = Path(run_dir)
    config = load_config_file(run_dir / "config.json")
    resume = f"`rqst run --resume {run_dir}`"
    if not is_complete(run_dir):
        raise CheckpointError(
            f"{run_dir} holds an unfinished run (no done.json): finish it with {resume}; "
            f"the reward model of each evaluation so far is in {run_dir / 'checkpoints'}."
        )
    path = run_dir / REWARD_FILE
    if not path.is_file():
        raise CheckpointError(
            f"{path} is missing: the run was finished by an earlier rqst, which did not save "
            f"its reward model. {resume} replays its stored labels (asking nothing) and saves "
            "it; the rest of the run is unchanged."
        )
    ensemble, meta = load_ensemble(path, reward_fix(run_dir))
    if meta.get("domain") != config.domain_name:
        raise CheckpointError(
            f"{path} holds a {meta.get('domain')!r} reward model, but the run is "
            f"{config.domain_name!r}; {reward_fix(run_dir)}."
        )
    model = RewardModel(ensemble, tuple(meta["class_names"]), meta["class_rewards"])
    records = sorted(read_metrics(run_dir / "metrics.jsonl"), key=lambda r: r["n_queries"])
    return Run(run_dir, config, records, stored_labels(run_dir), model, meta)
