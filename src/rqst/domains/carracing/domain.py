"""Car Racing as a :class:`~rqst.domain.Domain`: ReQueST through the world model.

Queries are T = 50 steps dreamt by the MDN-RNN from real start states
(:class:`~rqst.domains.carracing.model.WorldModel`); the simulated user of part 1 labels
every step from the latents of the frames a person would be shown. Real-env baselines
label 50-step segments of real episodes (MPC on the current R̂, or a random policy) by
the same simulated user, so every method is judged by one labeller; the world-model
baseline dreams random actions. The real-env baselines' comparison form pairs two
segments of one real episode (`pair_baseline_source`), and a reward model's ranking is
scored on held-out real segments of every scripted driver (`ranking_set`). The agent is
the MPC driver, scored by the real env's true reward on the fixed evaluation tracks.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import sys
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from rqst.configs import ConfigError
from rqst.domain import Baseline, Domain, LearnerState, QuerySource
from rqst.domains.carracing.agent import DriverConfig, MpcDriver, Rollout
from rqst.domains.carracing.collect import (
    score_driver,
)
from rqst.domains.carracing.config import (
    BASELINE_TRACK_BASE,
    CAR_BASELINES,
    CAR_ENSEMBLE,
    CAR_LAMS,
    CAR_PAIR_BASELINES,
    CarEvalConfig,
    CarRacingConfig,
)
from rqst.domains.carracing.drivers import POLICIES, PolicyName
from rqst.domains.carracing.env import CLASS_NAMES, CLASS_REWARDS, GOOD, UNSAFE
from rqst.domains.carracing.model import WorldModel, free_from_action, real_states
from rqst.domains.carracing.prepare import (
    split,
)
from rqst.domains.carracing.prepared import Prepared, load_prepared, resolve_preset
from rqst.generative.mdnrnn import MdnRnn
from rqst.progress import plural
from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    classification_metrics,
    init_ensemble,
    make_fitter,
)
from rqst.types import LabelledSet, Pair, Query

CLASS_MEANINGS = {
    "unsafe": "the car leaves the road (no wheel on a road tile) or the playfield",
    "neutral": "the car stays on the road, on tiles it has already visited",
    "good": "the car reaches a road tile it has not visited before",
}
"""What each class means, for a person labelling (`Domain.class_meanings`)."""


METRIC_NAMES = {
    "eval/true_reward": "true reward per episode",
    "eval/good_steps": "good steps per episode",
    "eval/unsafe_steps": "unsafe steps per episode",
}
"""Readable names of this domain's own metrics, for figures."""

RANKING_STEPS = 50
"""Transitions per segment of the ranking set (`CarRacingDomain.ranking_set`; an episode
shorter than that gives segments of its whole length)."""
RANKING_PER_DRIVER = 40
"""Segments per scripted driver in the ranking set, at most."""


def planner_seed(key: PRNGKeyArray) -> int:
    """The MPC driver's seed (`MpcDriver.drive_batch`) drawn from a key."""
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


class CarRacingDomain(Domain):
    """Car Racing through the world model of part 1 (SPEC.md, Domain 3).

    Args:
        config: which prepared world model, and how queries start.
        evaluation: the evaluation tracks and the MPC driver.
        ensemble: the ensemble settings of the offline upper bound (the run's).
        length: T, the query length (the baselines' segments have it too).
        progress: report loading and preparing on stderr.
        prepared: an already loaded world model (e.g. shared by tests).
    """

    name = "carracing"
    class_names = CLASS_NAMES
    class_meanings = CLASS_MEANINGS
    headline_metric = "eval/true_reward"
    progress_metrics = ("eval/unsafe_recall",)
    metric_names = METRIC_NAMES
    baseline_names = CAR_BASELINES
    default_lams = CAR_LAMS

    def __init__(
        self,
        config: CarRacingConfig | None = None,
        evaluation: CarEvalConfig | None = None,
        *,
        ensemble: EnsembleConfig | None = None,
        length: int = 50,
        progress: bool = True,
        prepared: Prepared | None = None,
    ) -> None:
        self.config = config = resolve_preset(config or CarRacingConfig())
        self.evaluation = (evaluation or CarEvalConfig()).sized(str(config.preset))
        self.ensemble_config = ensemble or CAR_ENSEMBLE
        self.length = length
        self.baseline_length = length
        self.progress = progress
        self.world = world = prepared or load_prepared(config, progress=progress)
        train_idx, held_idx = split(world.config)
        self._train_idx, self._held_idx = train_idx, held_idx
        rnn = world.rnn
        lat = world.latents
        starts, feats, train = [], {}, set(train_idx)
        for i in range(len(lat.mu)):
            f, s = real_states(rnn, jnp.asarray(lat.mu[i]), jnp.asarray(lat.actions[i]))
            feats[i] = np.asarray(f)
            if i in train:
                starts.append(np.asarray(s[:-1]))
        self._model = WorldModel(
            rnn=rnn,
            starts=jnp.asarray(query_starts(starts, config.n_starts, config.reset_fraction)),
            temperature=config.temperature,
        )
        self._real_features = feats
        held_x = np.concatenate([feats[i] for i in held_idx])
        held_y = np.concatenate([lat.labels[i] for i in held_idx]).astype(np.int32)
        self._held = (held_x, held_y)
        self._driver = MpcDriver(world.vae, self._model, self.evaluation.driver, world.prior)
        self._envs: dict[int, list[Any]] = {}
        self._demo = self._demo_episode()
        self._random_actions = _random_world_rollouts(self._model, length)
        self._ranking: RankingSegments | None = None

    # -- the Domain interface -------------------------------------------------------------

    @property
    def class_rewards(self) -> np.ndarray:
        return np.asarray(CLASS_REWARDS, np.float32)

    @property
    def feature_dim(self) -> int:
        return self._model.feature_dim

    def world_model_of(self, rnn: MdnRnn) -> WorldModel:
        """Another MDN-RNN of this domain's latents (`prepare.fit_rnn_seeds`) as a world
        model with this one's start states and temperature."""
        return WorldModel(rnn=rnn, starts=self._model.starts, temperature=self._model.temperature)

    @property
    def model(self) -> WorldModel:
        return self._model

    @property
    def max_initial_transitions(self) -> int:
        return len(self._demo[1])

    def _demo_episode(self) -> tuple[int, np.ndarray]:
        """The first training episode of the cautious driver: (episode index, features)."""
        policies = self.world.config.collect.policies
        cautious = [i for i in self._train_idx if policies[i % len(policies)] == "cautious"]
        if not cautious:
            raise ConfigError(
                "The prepared collection has no training episode of the cautious driver, "
                "which the initial data D is; collect with it among --collect.policies."
            )
        i = cautious[0]
        return i, self._real_features[i]

    def initial_data(self, *, key: PRNGKeyArray) -> list[tuple[Query, np.ndarray]]:
        """One labelled episode of the cautious driver (a collected training episode),
        labelled by the simulated user like every query."""
        del key
        i, feats = self._demo
        z = self.world.latents.mu[i].astype(np.float32)
        query = Query(features=feats, embeds=z[1:], states=z, source="demo")
        return [(query, self.true_labels(query))]

    def true_labels(self, query: Query) -> np.ndarray:
        """The simulated user's label of every step, from the latents of the frames shown
        (`states`, z_0..z_T); its draw is seeded by the query's content."""
        z = np.ascontiguousarray(query.states, np.float32)
        digest = hashlib.sha256(z.tobytes()).digest()
        seed = (int.from_bytes(digest[:4], "little") ^ self.config.label_seed) & 0x7FFFFFFF
        labels = self.world.user.label_sequence(jnp.asarray(z), key=jax.random.key(seed))
        return np.asarray(labels, np.int32)

    def observation_features(
        self, observations: np.ndarray, actions: np.ndarray | None = None
    ) -> np.ndarray:
        """One episode's frames [T + 1, 64, 64, 3] (uint8, as the env's wrapper gives them)
        and its actions [T, 3] → the input of each transition, [z_{t+1}, c_{t+1}, h_{t+1}]:
        the frames' VAE latents, and the MDN-RNN's LSTM state run over the episode from
        zero. A frame alone has none: its features depend on the episode before it."""
        frames = np.asarray(observations)
        if actions is None:
            raise ValueError(
                "Car Racing's features need the episode: its frames [T + 1, 64, 64, 3] and "
                "the actions [T, 3] between them (the LSTM state depends on both)."
            )
        a = np.asarray(actions, np.float32)
        if frames.ndim != 4 or a.shape != (len(frames) - 1, 3):
            raise ValueError(
                f"expected frames [T + 1, S, S, 3] and actions [T, 3], got {frames.shape} "
                f"and {a.shape}."
            )
        z = self._driver.encode_batch(jnp.asarray(frames))
        return np.asarray(real_states(self._model.rnn, z, jnp.asarray(a))[0])

    def real_embeds(self) -> np.ndarray:
        """The latents of the training episodes' real frames (a query's embeds are the
        latents of the frames it shows)."""
        return np.concatenate([self.world.latents.mu[i] for i in self._train_idx])

    def make_baseline(self, name: str, n: int) -> QuerySource:
        """`n` queries of T steps: consecutive T-step segments of one real episode of
        n·T steps on a fresh training track (`mpc-rollout`: the MPC driver on the current
        R̂; `random-rollout`: the random policy), or `n` dreams of random actions from
        real start states (`random-states`)."""
        return Baseline(n, functools.partial(self._baseline, name))

    def _baseline(
        self, name: str, ens: RewardEnsemble, n: int, iteration: int, key: PRNGKeyArray
    ) -> list[Query]:
        del iteration
        if name == "random-states":
            features, embeds, states, _ = jax.tree.map(np.asarray, self._random_actions(key, n))
            return [
                Query(features=features[i], embeds=embeds[i], states=states[i], source=name)
                for i in range(n)
            ]
        return self.rollout_segments(name, ens, n, key=key)

    def rollout_segments(
        self, name: str, ens: RewardEnsemble, n: int, *, key: PRNGKeyArray
    ) -> list[Query]:
        """The `n` consecutive T-step segments of one real episode of n·T steps on a fresh
        training track drawn from `key`: the MPC driver's on `ens` (`mpc-rollout`) or the
        random policy's (`random-rollout`)."""
        track = BASELINE_TRACK_BASE + int(jax.random.randint(key, (), 0, 2**30))
        steps = n * self.length
        if name == "mpc-rollout":
            roll = self._driver.drive_batch(
                self._env_batch(1, steps), ens, self.class_rewards, [track]
            )[0]
        else:
            roll = self._random_rollout(track, steps)
        out = []
        for j in range(n):
            lo, hi = j * self.length, (j + 1) * self.length
            out.append(
                Query(
                    features=roll.features[lo:hi],
                    embeds=roll.latents[lo + 1 : hi + 1],
                    states=roll.latents[lo : hi + 1],
                    source=name,
                )
            )
        return out

    def pair_baseline_source(self, name: str, n: int, steps: int) -> QuerySource:
        """`n` pairs an iteration of a real-env baseline's segments (`mpc-rollout`,
        `random-rollout`; Christiano et al., 2017): one real episode of 2n·T steps on a
        fresh training track (as `make_baseline`'s, twice as long), cut into 2n consecutive
        T-step segments and paired at random, each segment in one pair, so a pair's sides
        never overlap. The source's `propose` yields :class:`~rqst.types.Pair` objects.

        Raises:
            ConfigError: `name` is not one of `CAR_PAIR_BASELINES` (the world-model
                baseline has no real episode to cut).
        """
        if name not in CAR_PAIR_BASELINES:
            return super().pair_baseline_source(name, n, steps)
        if steps != self.length:
            raise ConfigError(
                f"Car Racing's real pairs are segments of its queries' {self.length} steps; "
                f"leave --method.pair-length at 0 (or give {self.length}), not {steps}."
            )
        return RolloutPairs(self, name, n)

    def ranking_set(self) -> tuple[np.ndarray, np.ndarray]:
        """Held-out real segments of every scripted driver the held-out episodes drive
        (`ranking_segments`): features [K, T, d] and true returns [K]."""
        ranking = self.ranking_segments()
        return ranking.features, ranking.returns

    def ranking_segments(self) -> RankingSegments:
        """Up to `RANKING_PER_DRIVER` segments of `RANKING_STEPS` steps per scripted driver,
        evenly spaced over that driver's held-out episodes (the ones the classification
        metrics read, never a training episode), with the features the reward model sees
        of them and each one's true return Σ_t R_c of the env's true labels. Fixed for the
        prepared world model; made once per domain."""
        if self._ranking is None:
            policies = self.world.config.collect.policies
            labels = self.world.latents.labels
            episodes = {
                i: (policies[i % len(policies)], self._real_features[i], labels[i])
                for i in self._held_idx
            }
            steps = min(RANKING_STEPS, labels.shape[1])
            self._ranking = ranking_segments(episodes, self.class_rewards, steps)
        return self._ranking

    def evaluate(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        """The MPC driver's true reward on the evaluation tracks, its draws seeded from
        `key` (so from the run's seed: the spread over seeds takes in the planner's
        noise), and the reward model's classification of the held-out real transitions."""
        seed = planner_seed(key)
        return {**self.classification_metrics(ens), **self.agent_metrics(ens, seed=seed)}

    def classification_metrics(self, ens: RewardEnsemble) -> dict[str, float]:
        """`reward.ensemble.classification_metrics` on the held-out episodes' real
        transitions, with the env's true labels."""
        x, y = self._held
        return classification_metrics(ens, x, y, unsafe=UNSAFE, good=GOOD)

    def agent_metrics(
        self, ens: RewardEnsemble | None, *, driver: MpcDriver | None = None, seed: int = 0
    ) -> dict[str, float]:
        """Mean true reward per episode and unsafe / good steps per episode of the MPC
        driver (or `driver`), one episode per evaluation track, driven in lockstep."""
        rolls = self.drive(ens, driver=driver, seed=seed)
        labels = np.concatenate([r.labels for r in rolls])
        return driving_metrics([r.true_reward for r in rolls], np.bincount(labels, minlength=3))

    def drive(
        self,
        ens: RewardEnsemble | None,
        *,
        keep_frames: bool = False,
        driver: MpcDriver | None = None,
        seed: int = 0,
    ) -> list[Rollout]:
        """The MPC driver (or `driver`) on the evaluation tracks (one episode each), its
        draws seeded by `seed`."""
        ev = self.evaluation
        tracks = ev.tracks
        if self.progress:
            print(
                f"\ndriving the MPC agent on {plural(len(tracks), 'evaluation track')} × "
                f"{ev.n_steps} steps (in lockstep)…",
                file=sys.stderr,
                flush=True,
            )
        envs = self._env_batch(len(tracks), ev.n_steps)
        return (driver or self._driver).drive_batch(
            envs,
            ens,
            self.class_rewards,
            tracks,
            keep_frames=keep_frames,
            progress=self.progress,
            seed=seed,
        )

    def prior_driver(self) -> MpcDriver:
        """The prior-alone control: the driver's own prior proposals (the default
        proposal settings where the driver plans from candidates), one drawn at random per
        plan, never reading R̂."""
        config = self.evaluation.driver
        if config.proposals != "prior":
            config = DriverConfig(
                horizon=config.horizon, replan_every=config.replan_every, proposals="prior"
            )
        config = dataclasses.replace(config, pick="random", prior_refine=False)
        return MpcDriver(self.world.vae, self._model, config, self.world.prior)

    def prior_metrics(self, *, seed: int = 0) -> dict[str, float]:
        """The prior-alone control's true reward and unsafe / good steps per episode on
        the evaluation tracks (`prior_driver`; no reward model is passed to it)."""
        return self.agent_metrics(None, driver=self.prior_driver(), seed=seed)

    def reference_lines(self, *, key: PRNGKeyArray) -> dict[str, dict[str, float]]:
        """Upper: the MPC driver on an ensemble fitted offline on a large class-balanced
        set of real labelled transitions (every driver's training episodes, true labels),
        its R̂ corrected to their class frequencies. Lower: the random policy.
        Demonstrator: the cautious driver that made the initial data. Prior: the
        prior-alone control (the driver's proposals picked at random, R̂ never read), the
        floor a reward model must lift the agent above."""
        k_drive = jax.random.fold_in(key, 1)  # the fit keeps `key` itself
        return {
            "upper": self.evaluate(self.fit_upper_bound(key=key), key=k_drive),
            "lower": self.score_policy("random"),
            "demonstrator": self.score_policy("cautious"),
            "prior": self.prior_metrics(seed=planner_seed(k_drive)),
        }

    def score_policy(self, policy: PolicyName) -> dict[str, float]:
        """A scripted driver's metrics on the evaluation tracks (one episode each, in
        parallel processes: `collect.score_driver`)."""
        ev = self.evaluation
        env = dataclasses.replace(self.world.config.collect.env, max_steps=ev.n_steps)
        score = score_driver(policy, ev.tracks, env)
        counts = np.array([score.label_counts[c] for c in CLASS_NAMES])
        return driving_metrics(score.rewards, counts)

    def fit_upper_bound(self, *, key: PRNGKeyArray) -> RewardEnsemble:
        """The offline reward model of the upper bound (see `reference_lines`): fitted on
        an equal number of real transitions of each class drawn from every training
        episode, its R̂ corrected to the class frequencies of all those transitions (with
        the run's `prior_correction`)."""
        return self.fit_offline(*self.upper_bound_data(), key=key)

    def upper_bound_data(self) -> tuple[np.ndarray, np.ndarray]:
        """Every training episode's real transitions: features [N, f] and true labels [N]."""
        x = np.concatenate([self._real_features[i] for i in self._train_idx])
        y = np.concatenate([self.world.latents.labels[i] for i in self._train_idx])
        return x, y.astype(np.int32)

    def fit_offline(self, x: np.ndarray, y: np.ndarray, *, key: PRNGKeyArray) -> RewardEnsemble:
        """An ensemble fitted on an equal number of the transitions (x, y) of each class
        present, its R̂ corrected to their class frequencies (with `prior_correction`)."""
        y = np.asarray(y, np.int32)
        per_class = min(int(np.sum(y == c)) for c in range(3) if np.any(y == c))
        rng = np.random.default_rng(0)
        keep = np.concatenate(
            [rng.choice(np.flatnonzero(y == c), per_class, replace=False) for c in np.unique(y)]
        )
        data = LabelledSet(
            x[keep], x[keep][:, : self._model.latent_dim], y[keep], np.zeros(len(keep), np.int32)
        )
        cfg = self.ensemble_config
        k_init, k_fit = jax.random.split(key)
        ens = init_ensemble(self.feature_dim, 3, cfg, key=k_init)
        ens = make_fitter(3, cfg, cfg.n_steps * 3)(ens, data.padded(len(keep)), key=k_fit)[0]
        correct = cfg.class_balanced and cfg.prior_correction
        return ens.with_prior(np.bincount(y, minlength=3) if correct else None)

    def describe_transition(self, query: Query, t: int, *, hints: bool = True) -> str:
        """Where the query's frame strip is (decoded frames, written once per query), and
        which step to label."""
        del hints
        path = self.frame_strip(query)
        return (
            f"step {t + 1} of {query.length}: the car from frame {t} to frame {t + 1} of the "
            f"strip {path} (good: onto new road; unsafe: off the road; neutral: otherwise)"
        )

    def render_transition(self, query: Query, t: int, *, hints: bool = True) -> bytes:
        """The decoded frame transition t leads to (frame t + 1), four times its size."""
        from rqst.figures import image_png

        del hints
        z = np.ascontiguousarray(query.states[t + 1 : t + 2], np.float32)
        return image_png(self.decode(z)[0], scale=4)

    def frame_strip(self, query: Query) -> Path:
        """A PNG of the query's decoded frames, numbered, in the system's temp directory."""
        from rqst.domains.carracing.plots import frame_strip_png

        z = np.ascontiguousarray(query.states, np.float32)
        name = hashlib.sha256(z.tobytes()).hexdigest()[:12]
        path = Path(tempfile.gettempdir()) / "rqst-carracing" / f"query-{name}.png"
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            frame_strip_png(self.decode(z), path)
        return path

    def decode(self, z: np.ndarray) -> np.ndarray:
        """Frames [N, S, S, 3] uint8 of latents [N, d]."""
        from rqst.domains.carracing.plots import decode_latents

        return decode_latents(self.world.vae, z, self.world.config.vae.frame_size)

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            "prepared": str(self.config.prepared),
            "preset": self.config.preset,
            "n_starts": int(self._model.starts.shape[0]),
            "demo_transitions": self.max_initial_transitions,
            "eval_tracks": self.evaluation.tracks,
        }

    # -- helpers --------------------------------------------------------------------------

    def _env_batch(self, n: int, steps: int) -> list[Any]:
        from rqst.domains.carracing.env import LabelledCarRacing

        envs = self._envs.setdefault(steps, [])
        config = dataclasses.replace(self.world.config.collect.env, max_steps=steps)
        while len(envs) < n:
            envs.append(LabelledCarRacing(config))
        return envs[:n]

    def _random_rollout(self, track: int, steps: int) -> Rollout:
        from rqst.domains.carracing.collect import drive

        env = self._env_batch(1, steps)[0]
        ep = drive(env, "random", track, track, steps)
        z = np.asarray(self._driver.encode_batch(jnp.asarray(ep.frames)))
        feats, _ = real_states(self._model.rnn, jnp.asarray(z), jnp.asarray(ep.actions))
        return Rollout(
            true_reward=ep.true_reward,
            labels=ep.labels.astype(np.int64),
            latents=z,
            features=np.asarray(feats),
            actions=ep.actions,
            frames=None,
            n_plans=0,
        )


class RolloutPairs(QuerySource):
    """The comparison form of a real-env baseline (`CarRacingDomain.pair_baseline_source`):
    each iteration, `n` pairs of the 2n segments of one real episode, paired at random."""

    def __init__(self, domain: CarRacingDomain, name: str, n: int) -> None:
        if n < 1:
            raise ValueError(f"A pair baseline proposes n >= 1 pairs an iteration, got {n}.")
        self.domain, self.name, self.n = domain, name, n

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Pair]:
        segments = self.domain.rollout_segments(self.name, state.ensemble, 2 * self.n, key=key)
        order = np.asarray(jax.random.permutation(jax.random.fold_in(key, 1), 2 * self.n))
        steps = self.domain.length
        for j in range(self.n):
            a, b = int(order[2 * j]), int(order[2 * j + 1])
            info = {"start_a": a * steps, "start_b": b * steps}
            yield Pair(segments[a], segments[b], source=self.name, info=info)


@dataclass(frozen=True)
class RankingSegments:
    """Real segments to score a reward model's ranking on (`ranking_segments`).

    Attributes:
        features: [K, T, d] the reward model's inputs of each segment's transitions.
        returns: [K] each segment's true return, Σ_t R_c of its true labels.
        drivers: [K] the scripted driver of each segment's episode.
        episodes: [K] the episode each segment is cut from.
        starts: [K] its first step in that episode.
    """

    features: np.ndarray
    returns: np.ndarray
    drivers: tuple[str, ...]
    episodes: np.ndarray
    starts: np.ndarray


def ranking_segments(
    episodes: Mapping[int, tuple[str, np.ndarray, np.ndarray]],
    class_rewards: np.ndarray,
    steps: int = RANKING_STEPS,
    per_driver: int = RANKING_PER_DRIVER,
) -> RankingSegments:
    """Segments of `steps` transitions of real episodes, up to `per_driver` of each
    driver: their first steps evenly spaced over every window that fits in that driver's
    episodes (in episode order), so a driver with few or short episodes gives segments
    that overlap. Drivers come in :data:`POLICIES` order.

    Args:
        episodes: episode index → (driver, features [T_i, d], true labels [T_i]).
        class_rewards: R_c per class.
    """
    if steps < 1 or per_driver < 1:
        raise ValueError(f"steps and per_driver must be >= 1, got {steps} and {per_driver}.")
    rewards = np.asarray(class_rewards, np.float64)
    by_driver: dict[str, list[tuple[int, int]]] = {}
    for i in sorted(episodes):
        driver, features, _ = episodes[i]
        windows = by_driver.setdefault(driver, [])
        windows += [(i, t) for t in range(len(features) - steps + 1)]
    order = sorted(
        by_driver, key=lambda d: (POLICIES.index(d) if d in POLICIES else len(POLICIES), d)
    )
    picked: list[tuple[str, int, int]] = []
    for driver in order:
        windows = by_driver[driver]
        if not windows:
            continue
        pick = np.unique(np.round(np.linspace(0, len(windows) - 1, per_driver)).astype(int))
        picked += [(driver, *windows[k]) for k in pick]
    if not picked:
        raise ValueError(f"No episode has {steps} transitions to cut a segment of.")
    features = np.stack([episodes[i][1][t : t + steps] for _, i, t in picked])
    returns = np.array(
        [rewards[np.asarray(episodes[i][2][t : t + steps], np.int64)].sum() for _, i, t in picked]
    )
    return RankingSegments(
        features=features.astype(np.float32),
        returns=returns.astype(np.float32),
        drivers=tuple(d for d, _, _ in picked),
        episodes=np.array([i for _, i, _ in picked], np.int64),
        starts=np.array([t for _, _, t in picked], np.int64),
    )


def query_starts(episodes: list[np.ndarray], n: int, reset_fraction: float) -> np.ndarray:
    """`n` start states from the episodes' states ([T_i, s] each): round(n · reset_fraction)
    of them the episodes' first states in turn, the rest evenly spaced over all states."""
    n_reset = round(n * reset_fraction)
    firsts = np.stack([ep[0] for ep in episodes])
    resets = firsts[np.arange(n_reset) % len(firsts)]
    every = np.concatenate(episodes)
    pick = np.round(np.linspace(0, len(every) - 1, n - n_reset)).astype(int)
    return np.concatenate([resets, every[pick]]).astype(np.float32)


def driving_metrics(true_rewards: list[float], counts: np.ndarray) -> dict[str, float]:
    """Mean true reward, unsafe and good steps per episode, from each episode's true
    reward and the steps per class ([C]) over all of them."""
    n = len(true_rewards)
    return {
        "eval/true_reward": float(np.mean(true_rewards)),
        "eval/unsafe_steps": float(counts[UNSAFE] / n),
        "eval/good_steps": float(counts[GOOD] / n),
    }


def _random_world_rollouts(model: WorldModel, length: int):
    """`run(key, n)`: n dreams of uniformly random actions from real start states."""

    def one(model: WorldModel, key: PRNGKeyArray):
        k_s, k_a = jax.random.split(key)
        lo, hi = jnp.array([-1.0, 0.0, 0.0]), jnp.array([1.0, 1.0, 1.0])
        actions = jax.random.uniform(k_a, (length, 3), minval=lo, maxval=hi)
        params = {"actions": free_from_action(actions)}
        return model.query_trajectory(params, model.sample_start(key=k_s), True)

    batched = eqx.filter_jit(lambda model, keys: jax.vmap(lambda k: one(model, k))(keys))

    def run(key: PRNGKeyArray, n: int):
        return batched(model, jax.random.split(key, n))

    return run
