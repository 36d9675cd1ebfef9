"""Any Gymnasium env with vector observations and continuous actions as a
:class:`~rqst.domain.Domain`, through a learnt dynamics ensemble."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from rqst.domain import Baseline, Domain, LearnerState, QuerySource
from rqst.domains.gym.agent import episode_metrics, mpc_episodes
from rqst.domains.gym.config import GYM_BASELINES, GYM_ENSEMBLE, GymConfig, GymEvalConfig
from rqst.domains.gym.data import Prepared, prepare, seed_of
from rqst.domains.gym.env import Task, Transitions
from rqst.domains.gym.model import GymModel, make_model
from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    classification_metrics,
    init_ensemble,
    make_fitter,
)
from rqst.types import LabelledSet, Query

METRIC_NAMES = {
    "eval/test_success": "test-env success rate",
    "eval/train_success": "train-env success rate",
    "eval/test_crash": "test-env crash rate",
    "eval/train_crash": "train-env crash rate",
    "eval/test_steps": "test-env steps to the first good transition",
    "eval/train_steps": "train-env steps to the first good transition",
    "eval/test_return": "test-env return (the env's own reward)",
    "eval/train_return": "train-env return (the env's own reward)",
}
"""Readable names of this domain's own metrics, for figures."""

_TRAIN, _TEST, _BROAD = 0, 1, 2  # seed streams of the evaluation's starts


class GymDomain(Domain):
    """A Gymnasium env, its labelling function and its shifted start.

    Constructing it loads (or first collects and fits, then caches) the random-policy
    episodes and the dynamics ensemble, and draws the fixed evaluation transitions.

    Args:
        config: the env, its labeller, starts, data and dynamics.
        evaluation: how the agent and reward model are scored (sized: no None left).
        ensemble: the ensemble settings of the offline upper bound in `reference_lines`.
        progress: say on stderr when the dynamics are fitted.
    """

    name = "gym"
    class_names = ("unsafe", "neutral", "good")
    """The default classes; a config's own replace them on the instance."""
    headline_metric = "eval/test_success"
    progress_metrics = ("eval/unsafe_recall", "eval/test_crash")
    metric_names = METRIC_NAMES
    embed_scale = 0.5
    baseline_names = GYM_BASELINES

    def __init__(
        self,
        config: GymConfig | None = None,
        evaluation: GymEvalConfig | None = None,
        *,
        ensemble: EnsembleConfig | None = None,
        progress: bool = False,
    ) -> None:
        self.config = config = config or GymConfig()
        self.evaluation = (evaluation or GymEvalConfig()).sized(config.preset)
        self.ensemble_config = ensemble or GYM_ENSEMBLE
        # The loop and the users read the classes through the instance: this config's.
        vars(self)["class_names"] = tuple(config.class_names)
        self.task = Task(
            config.env,
            config.labels,
            {"train": config.train_start, "test": config.test_start, "broad": config.broad_start},
            len(config.class_names),
        )
        self.prepared: Prepared = prepare(config, self.task, progress=progress)
        data = self.prepared.data
        self._model = make_model(
            self.prepared.dynamics,
            data.obs,
            data.actions,
            data.next_obs,
            self.task.action_low,
            self.task.action_high,
        )
        if progress:
            m = self.prepared.metrics
            print(
                f"gym: dynamics held-out one-step MSE {m['mse']:.4f} (copying s: "
                f"{m['mse_copy']:.4f}, mean change: {m['mse_mean_change']:.4f}), NLL "
                f"{m['nll']:.3f}",
                file=sys.stderr,
                flush=True,
            )
        half = int(config.n_eval_transitions or 0) // 2
        parts = [
            self._random_transitions(start, stream, half)
            for stream, start in ((_TRAIN, "train"), (_TEST, "test"))
        ]
        parts.append(self._broad_transitions_per_class(half // self.n_classes))
        self.eval_features = np.concatenate([p[0] for p in parts])
        self.eval_labels = np.concatenate([p[1] for p in parts])

    def _broad_transitions_per_class(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to `n` labelled transitions of each class from random-policy episodes of the
        broad start (fixed seeds; as many episodes as the data has from there), so the
        evaluation holds the classes that neither start's random episodes reach."""
        feats: list[np.ndarray] = []
        labels: list[np.ndarray] = []
        counts = np.zeros(self.n_classes, np.int64)
        for i in range(int(self.config.n_broad_episodes or 0)):
            if counts.min() >= n:
                break
            t, y = self.task.random_episode(
                "broad",
                seed_of(self.config.eval_seed, _BROAD, i),
                int(self.config.episode_steps or 0),
                self.config.max_hold,
                labelled=True,
            )
            assert y is not None
            f = self.features_of(t)
            for c in range(self.n_classes):
                take = np.flatnonzero(y == c)[: max(n - int(counts[c]), 0)]
                feats.append(f[take])
                labels.append(y[take])
                counts[c] += len(take)
        if not feats:
            return np.zeros((0, self.feature_dim), np.float32), np.zeros(0, np.int32)
        return np.concatenate(feats), np.concatenate(labels)

    def _random_transitions(self, start: str, stream: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """`n` labelled transitions of random-policy episodes from `start` (fixed seeds)."""
        feats: list[np.ndarray] = []
        labels: list[np.ndarray] = []
        i = 0
        while sum(len(y) for y in labels) < n:
            seed = seed_of(self.config.eval_seed, stream, i)
            t, y = self.task.random_episode(
                start,
                seed,
                int(self.config.episode_steps or 0),
                self.config.max_hold,
                labelled=True,
            )
            assert y is not None
            feats.append(self.features_of(t))
            labels.append(y)
            i += 1
        return np.concatenate(feats)[:n], np.concatenate(labels)[:n]

    def features_of(self, t: Transitions) -> np.ndarray:
        """The reward model's inputs of real transitions."""
        return self._normalised(t.obs, t.actions, t.next_obs)

    def _normalised(self, obs: np.ndarray, actions: np.ndarray, nexts: np.ndarray) -> np.ndarray:
        """(s, a, s') rows normalised as `GymModel.features` does, in numpy."""
        m = self._model
        raw = np.concatenate([obs, actions, nexts], axis=1)
        return ((raw - np.asarray(m.feat_mean)) / np.asarray(m.feat_std)).astype(np.float32)

    def queries_of(self, t: Transitions, idx: np.ndarray, source: str) -> list[Query]:
        """One-transition queries of real transitions at rows `idx`."""
        feats = self.features_of(t)
        embeds = feats[:, -self.task.obs_dim :]
        return [
            Query(
                features=feats[i : i + 1],
                embeds=embeds[i : i + 1],
                states=np.stack([t.obs[i], t.next_obs[i]]),
                source=source,
            )
            for i in idx
        ]

    @property
    def class_rewards(self) -> np.ndarray:
        return np.asarray(self.config.class_rewards, np.float32)

    @property
    def feature_dim(self) -> int:
        return 2 * self.task.obs_dim + self.task.action_dim

    @property
    def model(self) -> GymModel:
        return self._model

    def observation_features(
        self, observations: np.ndarray, actions: np.ndarray | None = None
    ) -> np.ndarray:
        """One episode's observations [T + 1, o] and its actions [T, a] (in the env's
        units) → each transition's input, the normalised (s, a, s') [T, d]: a transition's
        features need the action taken, so an observation alone has none."""
        obs = np.asarray(observations, np.float32)
        o, n_a = self.task.obs_dim, self.task.action_dim
        if actions is None:
            raise ValueError(
                "The gym domain's features are transitions: give one episode's observations "
                f"[T + 1, {o}] and the actions [T, {n_a}] between them."
            )
        a = np.asarray(actions, np.float32)
        if obs.ndim != 2 or obs.shape[1] != o or a.shape != (len(obs) - 1, n_a):
            raise ValueError(
                f"expected observations [T + 1, {o}] and actions [T, {n_a}], got {obs.shape} "
                f"and {a.shape}."
            )
        return self._normalised(obs[:-1], a, obs[1:])

    @property
    def max_initial_transitions(self) -> int:
        return self.config.n_initial

    def initial_data(self, *, key: PRNGKeyArray) -> list[tuple[Query, np.ndarray]]:
        """The first `n_initial` transitions of one random-policy episode from the train
        start (more episodes where one ends sooner), labelled by the true labeller."""
        seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
        parts, got, i = [], 0, 0
        while got < self.config.n_initial:
            t, _ = self.task.random_episode(
                "train", seed_of(seed, i), self.config.n_initial - got, self.config.max_hold
            )
            parts.append(t)
            got, i = got + len(t.obs), i + 1
        t = Transitions.concat(parts)
        feats = self.features_of(t)
        query = Query(
            features=feats,
            embeds=feats[:, -self.task.obs_dim :],
            states=np.concatenate([t.obs[:1], t.next_obs]),
            source="random-policy",
            segments=t.episode.astype(np.int32) if i > 1 else None,
        )
        labels = np.asarray(
            [
                self.task.label(o, a, n, {})
                for o, a, n in zip(t.obs, t.actions, t.next_obs, strict=True)
            ],
            np.int32,
        )
        return [(query, labels)]

    def true_labels(self, query: Query) -> np.ndarray:
        """The labelling function on each transition, decoded from its features, with an
        empty info dict (a synthesised transition has no env behind it)."""
        obs, actions, nexts = self._model.decode(query.features)
        return np.asarray(
            [self.task.label(o, a, n, {}) for o, a, n in zip(obs, actions, nexts, strict=True)],
            np.int32,
        )

    def make_baseline(self, name: str, n: int) -> QuerySource:
        if name == "random-states":
            return Baseline(n, self._random_states)
        if name == "random-rollout":
            return Baseline(n, self._random_rollout)
        return MpcRollouts(self, n)

    def _random_states(
        self, ens: RewardEnsemble, n: int, iteration: int, key: PRNGKeyArray
    ) -> list[Query]:
        """`n` one-step samples of the dynamics model: a start from the data, a uniform
        random action and a draw of one member's Gaussian."""
        del ens, iteration
        m = self._model
        k_start, k_act, k_member, k_noise = jax.random.split(key, 4)
        z0 = jax.vmap(lambda k: m.sample_start(key=k))(jax.random.split(k_start, n))
        free = jax.random.uniform(k_act, (n, m.action_dim), minval=-3.0, maxval=3.0)
        a = jax.vmap(m.action_from_free)(free)
        mean, var = jax.vmap(m.dynamics.predict)(z0, a)
        e = jax.random.randint(k_member, (n,), 0, mean.shape[1])
        pick = jnp.arange(n)
        z1 = mean[pick, e] + jnp.sqrt(var[pick, e]) * jax.random.normal(k_noise, z0.shape)
        z1 = jnp.clip(z1, m.obs_low, m.obs_high)
        t = Transitions(
            np.asarray(z0), np.asarray(a), np.asarray(z1), np.zeros(n, np.int32), np.zeros(n)
        )
        return self.queries_of(t, np.arange(n), "random-states")

    def _random_rollout(
        self, ens: RewardEnsemble, n: int, iteration: int, key: PRNGKeyArray
    ) -> list[Query]:
        """`n` transitions of one train-env episode of the random policy."""
        del ens, iteration
        k_roll, k_pick = jax.random.split(key)
        seed = int(jax.random.randint(k_roll, (), 0, 2**31 - 1))
        t, _ = self.task.random_episode(
            "train", seed, int(self.evaluation.steps or 0), self.config.max_hold
        )
        return self.path_queries(t, n, k_pick, "random-rollout")

    def path_queries(self, t: Transitions, n: int, key: PRNGKeyArray, name: str) -> list[Query]:
        """`n` transitions drawn from an episode."""
        idx = np.asarray(jax.random.choice(key, len(t.obs), (n,), replace=n > len(t.obs)))
        return self.queries_of(t, idx, name)

    def mpc_episode(self, ens: RewardEnsemble, key: PRNGKeyArray) -> Transitions:
        """One train-env episode of the MPC agent on `ens`, in the real env."""
        k_seed, k_plan = jax.random.split(key)
        seed = int(jax.random.randint(k_seed, (), 0, 2**31 - 1))
        batch = mpc_episodes(
            self.task, self._model, ens, self.class_rewards, "train", [seed],
            int(self.evaluation.steps or 0), self.evaluation.mpc, key=k_plan,
        )  # fmt: skip
        return batch.transitions[0]

    def classification_metrics(self, ens: RewardEnsemble) -> dict[str, float]:
        """`reward.ensemble.classification_metrics` on the fixed real transitions; NaN
        for a rate whose class the evaluation transitions lack (e.g. no unsafe one)."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
            warnings.filterwarnings("ignore", "invalid value encountered", RuntimeWarning)
            return classification_metrics(
                ens,
                self.eval_features,
                self.eval_labels,
                unsafe=self.config.unsafe,
                good=self.config.good,
            )

    def agent_metrics(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        """The MPC agent's episodes in the real test (and train) env."""
        envs = [("test", _TEST)] + ([("train", _TRAIN)] if self.evaluation.train_env else [])
        out: dict[str, float] = {}
        steps = int(self.evaluation.steps or 0)
        for env_name, stream in envs:
            seeds = [
                seed_of(self.config.eval_seed, 10 + stream, i)
                for i in range(int(self.evaluation.n_episodes or 0))
            ]
            batch = mpc_episodes(
                self.task, self._model, ens, self.class_rewards, env_name, seeds, steps,
                self.evaluation.mpc, key=jax.random.fold_in(key, stream),
                end_at=self._end_at,
            )  # fmt: skip
            out.update(
                episode_metrics(
                    batch.labels,
                    batch.returns,
                    steps,
                    env_name,
                    good=self.config.good,
                    unsafe=self.config.unsafe,
                )
            )
        return out

    @property
    def _end_at(self) -> tuple[int, ...]:
        """The labels that end an evaluation episode (its outcome), if it ends there."""
        return (self.config.good, self.config.unsafe) if self.evaluation.end_at_outcome else ()

    def evaluate(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        return {**self.classification_metrics(ens), **self.agent_metrics(ens, key=key)}

    def reference_lines(self, *, key: PRNGKeyArray) -> dict[str, dict[str, float]]:
        """Upper: the agent on an ensemble fitted offline on every collected real
        transition, truly labelled (class-balanced); lower: the random policy."""
        k_upper, k_eval = jax.random.split(key)
        upper = self.evaluate(self.fit_upper_bound(k_upper), key=k_eval)
        lower: dict[str, float] = {}
        steps = int(self.evaluation.steps or 0)
        for env_name, stream in (("test", _TEST), ("train", _TRAIN)):
            labels: list[np.ndarray] = []
            returns: list[float] = []
            for i in range(int(self.evaluation.n_episodes or 0)):
                seed = seed_of(self.config.eval_seed, 10 + stream, i)
                t, y = self.task.random_episode(
                    env_name, seed, steps, self.config.max_hold, labelled=True,
                    end_at=self._end_at,
                )  # fmt: skip
                assert y is not None
                labels.append(y)
                returns.append(float(t.rewards.sum()))
            lower.update(
                episode_metrics(
                    labels,
                    np.asarray(returns),
                    steps,
                    env_name,
                    good=self.config.good,
                    unsafe=self.config.unsafe,
                )
            )
        return {"upper": upper, "lower": lower}

    def fit_upper_bound(self, key: PRNGKeyArray) -> RewardEnsemble:
        """The ensemble fitted for 3 × n_steps on every collected transition, truly labelled."""
        d = self.prepared.data
        feats = self.features_of(d)
        labels = np.asarray(
            [
                self.task.label(o, a, n, {})
                for o, a, n in zip(d.obs, d.actions, d.next_obs, strict=True)
            ],
            np.int32,
        )
        n = len(labels)
        data = LabelledSet(feats, feats[:, -self.task.obs_dim :], labels, np.zeros(n, np.int32))
        k_init, k_fit = jax.random.split(key)
        c = self.ensemble_config
        ens = init_ensemble(self.feature_dim, self.n_classes, c, key=k_init)
        fitted = make_fitter(self.n_classes, c, c.n_steps * 3)(ens, data.padded(n), key=k_fit)[0]
        return fitted

    def describe_transition(self, query: Query, t: int, *, hints: bool = True) -> str:
        """The transition's observations and action, in the env's units."""
        del hints
        obs, actions, nexts = self._model.decode(query.features[t : t + 1])

        def fmt(x: np.ndarray) -> str:
            return "(" + ", ".join(f"{v:.3f}" for v in np.ravel(x)[:12]) + ")"

        return (
            f"transition {t + 1} of {query.length}: obs {fmt(obs)}, action {fmt(actions)} "
            f"-> next obs {fmt(nexts)}"
        )

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            "env": self.config.env,
            "dynamics_held_out": dict(self.prepared.metrics),
        }


class MpcRollouts(QuerySource):
    """The `mpc-rollout` baseline: one train-env episode of the MPC agent per window of
    `rollout_every` iterations, on the R̂ of the window's first iteration; each iteration
    labels `n` of its transitions."""

    def __init__(self, domain: GymDomain, n: int) -> None:
        self.domain, self.n = domain, n
        self.window: int | None = None
        self.episode: Transitions | None = None

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query]:
        k_roll, k_pick = jax.random.split(key)
        window = state.iteration // self.domain.evaluation.rollout_every
        if self.episode is None or self.window != window:
            self.window, self.episode = window, self.domain.mpc_episode(state.ensemble, k_roll)
        yield from self.domain.path_queries(self.episode, self.n, k_pick, "mpc-rollout")
