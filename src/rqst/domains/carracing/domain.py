"""Car Racing as a :class:`~rqst.domain.Domain`: ReQueST through the world model.

Queries are T = 50 steps dreamt by the MDN-RNN from real start states
(:class:`~rqst.domains.carracing.model.WorldModel`); the simulated user of part 1 labels
every step from the latents of the frames a person would be shown. Real-env baselines
label 50-step segments of real episodes (MPC on the current R̂, or a random policy) by
the same simulated user, so every method is judged by one labeller; the world-model
baseline dreams random actions. The agent is the MPC driver, scored by the real env's
true reward on the fixed evaluation tracks.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jaxtyping import PRNGKeyArray

from rqst.configs import ConfigError
from rqst.domain import Baseline, Domain, QuerySource
from rqst.domains.carracing.agent import DriverConfig, MpcDriver, Rollout
from rqst.domains.carracing.collect import (
    EVAL_TRACK_SEEDS,
    TRACK_SEED_BASE,
    Collection,
    collection_dir,
    score_driver,
)
from rqst.domains.carracing.drivers import PolicyName
from rqst.domains.carracing.env import CLASS_NAMES, CLASS_REWARDS, GOOD, UNSAFE
from rqst.domains.carracing.model import WorldModel, free_from_action, real_states
from rqst.domains.carracing.prepare import (
    PRESETS,
    Latents,
    PrepareConfig,
    PresetName,
    collected,
    encode_episodes,
    fit_rnn_step,
    fit_user_step,
    fit_vae_step,
    rnn_dir,
    split,
    user_dir,
    vae_dir,
)
from rqst.domains.carracing.user import UserModel
from rqst.generative.mdnrnn import MdnRnn
from rqst.generative.vae import Vae
from rqst.progress import plural
from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    classification_metrics,
    init_ensemble,
    make_fitter,
)
from rqst.types import LabelledSet, Query

CAR_LAMS = {"u": math.inf, "pos": math.inf, "neg": math.inf, "n": math.inf}
"""λ per AF here: ∞ for every AF (only actions free), the paper's best on Car Racing."""

CAR_ENSEMBLE = EnsembleConfig(hidden=(256, 256))
"""The SPEC's reward ensemble on [z, c, h] (as the reference implementation's): m = 4
members, 2 × 256."""

EVAL_SIZES: dict[str, tuple[int, int]] = {"smoke": (2, 100), "fast": (5, 500), "paper": (10, 1000)}
"""Each preset's default evaluation: (tracks, steps per track). `paper` drives the
paper's 10 × 1,000; `smoke` only checks the plumbing."""

PREPARE_TIMES = {
    "smoke": "1–2 minutes",
    "fast": "about 20 minutes",
    "paper": "75–90 minutes (estimated)",
}
"""How long preparing each preset takes from nothing on a 2-core laptop-class CPU."""

SMOKE_NOTE = (
    "the smoke world model is for testing the plumbing only: its tiny models learn next to "
    "nothing (flat reconstructions, a user that answers one class); use --preset fast for "
    "results."
)

BASELINE_TRACK_BASE = 5_000_000
"""Tracks of the real-env baselines' episodes and of the demonstration lie from here up:
neither the evaluation tracks (below 1,000,000) nor any collection's."""


@dataclass(frozen=True)
class CarRacingConfig:
    """Which prepared world model a run uses, and how its queries start."""

    prepared: Annotated[Path, tyro.conf.arg(aliases=("--prepared",))] = Path("carracing")
    """The directory `rqst carracing prepare --out DIR` writes (also `--prepared DIR`)."""
    preset: Annotated[PresetName | None, tyro.conf.arg(aliases=("--preset",))] = None
    """Which world model of that directory (also `--preset`): `smoke`, `fast` or `paper`;
    by default the one the directory holds (`fast` for a directory that holds none)."""
    prepare_missing: bool = True
    """Prepare the preset's world model first when the directory has none of it yet (a
    directory that holds only another preset's is refused either way)."""
    n_starts: int = 1024
    """Real start states (latent and LSTM state of a training episode's step) that queries
    are drawn from: `reset_fraction` of them the episodes' first states (the car standing
    where the env's reset puts it, as every evaluation episode begins), the rest spread
    evenly over the training episodes."""
    reset_fraction: float = 0.5
    """The share of query starts that are episodes' first states."""
    temperature: float = 1.0
    """τ of the MDN's mixture weights, for λ = ∞ and the cross-entropy term."""
    label_seed: int = 0
    """Seeds the simulated user's draws (each query's draw also depends on its content)."""

    def __post_init__(self) -> None:
        if self.n_starts < 1:
            raise ValueError(f"CarRacingConfig.n_starts must be >= 1, got {self.n_starts}.")
        if not 0 <= self.reset_fraction <= 1:
            raise ValueError(
                f"CarRacingConfig.reset_fraction must lie in [0, 1], got {self.reset_fraction}."
            )
        if not self.temperature > 0:
            raise ValueError(f"CarRacingConfig.temperature must be > 0, got {self.temperature}.")

    def resolved(self) -> CarRacingConfig:
        """This config with its preset named: the one `prepared` holds when none is given."""
        if self.preset is not None:
            return self
        return dataclasses.replace(self, preset=cast(PresetName, default_preset(self.prepared)))


@dataclass(frozen=True)
class CarEvalConfig:
    """How the Car Racing agent and reward model are scored."""

    n_tracks: int | None = None
    """Evaluation tracks driven: track seeds `first_track`, `first_track` + 1, … (default:
    the preset's, `EVAL_SIZES`: 2 for smoke, 5 for fast, 10 for paper)."""
    first_track: int = EVAL_TRACK_SEEDS[0]
    """The first evaluation track's seed (100: the fixed evaluation tracks; e.g. 200 for
    tracks no test, collection or baseline uses: all of those lie at 100–109 or from
    1,000,000 up)."""
    steps: int | None = None
    """Steps per evaluation episode, over which the env's true reward sums (default: the
    preset's: 100 for smoke, 500 for fast, 1,000 for paper)."""
    driver: DriverConfig = field(default_factory=DriverConfig)
    """The deployed MPC driver's planner."""

    def __post_init__(self) -> None:
        if self.n_tracks is not None and self.n_tracks < 1:
            raise ValueError(f"CarEvalConfig.n_tracks must be >= 1, got {self.n_tracks}.")
        n_tracks = self.n_tracks or 0
        if self.first_track < 0 or self.first_track + n_tracks > TRACK_SEED_BASE:
            raise ValueError(
                f"CarEvalConfig.first_track must be >= 0 with first_track + n_tracks <= "
                f"{TRACK_SEED_BASE} (collected tracks lie from there up), got first_track="
                f"{self.first_track}, n_tracks={self.n_tracks}."
            )
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"CarEvalConfig.steps must be >= 1, got {self.steps}.")

    def sized(self, preset: str) -> CarEvalConfig:
        """This config with the preset's evaluation size wherever it gives none."""
        n_tracks, steps = EVAL_SIZES[preset]
        return dataclasses.replace(
            self,
            n_tracks=n_tracks if self.n_tracks is None else self.n_tracks,
            steps=steps if self.steps is None else self.steps,
        )

    @property
    def tracks(self) -> list[int]:
        """The evaluation tracks' seeds."""
        return list(range(self.first_track, self.first_track + _set(self.n_tracks, "n_tracks")))

    @property
    def n_steps(self) -> int:
        """Steps per evaluation episode."""
        return _set(self.steps, "steps")


def _set(value: int | None, name: str) -> int:
    """A size field of CarEvalConfig, which must be set by now."""
    if value is None:
        raise ValueError(
            f"CarEvalConfig.{name} is not set: give it, or take a preset's with .sized(preset)."
        )
    return value


@dataclass
class Prepared:
    """A prepared world model, loaded: VAE, MDN-RNN, simulated user and the data."""

    config: PrepareConfig
    vae: Vae
    rnn: MdnRnn
    user: UserModel
    collection: Collection
    latents: Latents


def presets_in(root: Path) -> dict[str, str]:
    """The presets whose world model the directory `root` holds: `complete` (its VAE,
    MDN-RNN and simulated user are fitted) or `partial` (begun, e.g. some episodes)."""
    held = {}
    for name, config in PRESETS.items():
        fitted = (vae_dir(root, config), rnn_dir(root, config), user_dir(root, config))
        if all((d / "metrics.json").exists() for d in fitted):
            held[name] = "complete"
        elif collection_dir(root, config.collect).exists():
            held[name] = "partial"
    return held


def default_preset(root: Path) -> str:
    """The preset a run of the directory `root` uses when none is named: the one whose
    world model it holds (`fast` among several), else the one it has begun, else `fast`."""
    held = presets_in(Path(root))
    for state in ("complete", "partial"):
        names = [n for n, s in held.items() if s == state]
        if names:
            return "fast" if "fast" in names else names[0]
    return "fast"


def _describe_held(held: dict[str, str]) -> str:
    complete = [n for n, s in held.items() if s == "complete"]
    partial = [n for n, s in held.items() if s == "partial"]
    parts = []
    if complete:
        parts.append(f"the world model of preset {' and '.join(complete)}")
    if partial:
        parts.append(f"an unfinished preparation of {' and '.join(partial)}")
    return ", and ".join(parts)


def check_prepared(root: Path, preset: str) -> None:
    """Refuses a directory that holds another preset's world model and none of this one.

    Raises:
        ConfigError: naming the preset(s) it holds (finished or not) and what to do.
    """
    root = Path(root)
    if not root.exists():
        return
    held = presets_in(root)
    if preset in held:
        return
    if held:
        first = next((n for n, s in held.items() if s == "complete"), next(iter(held)))
        raise ConfigError(
            f"{root} holds {_describe_held(held)}, not {preset!r}. Pass --preset {first} "
            f"(or leave --preset out), or prepare {preset!r} with `rqst carracing prepare "
            f"--preset {preset} --out {root}` (or pick another --prepared directory)."
        )


def announce_preparing(root: Path, preset: str, missing: list[str]) -> str:
    """The line said before a world model is prepared: what, where and how long."""
    where = (
        f"{root} does not exist (check the path if you meant an existing one): preparing"
        if not Path(root).exists()
        else f"{root} lacks the {preset!r} world model's {', '.join(missing)}: preparing"
    )
    return (
        f"{where} the {preset!r} world model there (collect episodes, fit the VAE, the "
        f"MDN-RNN and the simulated user; {PREPARE_TIMES[preset]} on 2 cores from nothing, "
        "resumable: Ctrl-C keeps every finished step)."
    )


def load_prepared(config: CarRacingConfig, *, progress: bool = True) -> Prepared:
    """The preset's world model under `config.prepared`, preparing what is missing when
    `config.prepare_missing` (each step is cached; a finished one is only loaded).

    Raises:
        ConfigError: another preset's directory, or missing steps with prepare_missing off.
        CheckpointError / EpisodeFileError: a corrupt file, naming it and the fix.
    """
    config = config.resolved()
    preset = str(config.preset)
    root = Path(config.prepared)
    check_prepared(root, preset)
    prep = PRESETS[preset]
    missing = [
        d.name
        for d in (vae_dir(root, prep), rnn_dir(root, prep), user_dir(root, prep))
        if not (d / "metrics.json").exists()
    ]
    if missing and not config.prepare_missing:
        if not root.exists():
            raise ConfigError(
                f"--prepared {root} does not exist. Check the path, or prepare a world "
                f"model there with `rqst carracing prepare --preset {preset} --out {root}` "
                "(or allow --carracing.prepare-missing)."
            )
        raise ConfigError(
            f"{root} lacks the {preset!r} world model ({', '.join(missing)}); "
            f"run `rqst carracing prepare --preset {preset} --out {root}`, or "
            "allow --carracing.prepare-missing."
        )
    if missing:
        print(announce_preparing(root, preset, missing), file=sys.stderr, flush=True)
    elif progress:
        print(f"loading the {preset!r} world model from {root}", file=sys.stderr)
    if preset == "smoke":
        print(f"note: {SMOKE_NOTE}", file=sys.stderr)
    vae = fit_vae_step(prep, root, progress=progress)
    rnn = fit_rnn_step(prep, root, progress=progress).model
    user = fit_user_step(prep, root, progress=progress).model
    collection = collected(prep, root)
    latents, _ = encode_episodes(vae.model, collection, vae.directory)
    return Prepared(prep, vae.model, rnn, user, collection, latents)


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
    baseline_names = ("mpc-rollout", "random-rollout", "random-states")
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
        self.config = config = (config or CarRacingConfig()).resolved()
        self.evaluation = (evaluation or CarEvalConfig()).sized(str(config.preset))
        self.ensemble_config = ensemble or CAR_ENSEMBLE
        self.length = length
        self.baseline_length = length
        self.progress = progress
        self.world = world = prepared or load_prepared(config, progress=progress)
        train_idx, held_idx = split(world.config)
        self._train_idx = train_idx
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
        self._driver = MpcDriver(world.vae, self._model, self.evaluation.driver)
        self._envs: dict[int, list[Any]] = {}
        self._demo = self._demo_episode()
        self._random_actions = _random_world_rollouts(self._model, length)

    # -- the Domain interface -------------------------------------------------------------

    @property
    def class_rewards(self) -> np.ndarray:
        return np.asarray(CLASS_REWARDS, np.float32)

    @property
    def feature_dim(self) -> int:
        return self._model.feature_dim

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

    def baseline_source(self, name: str, n: int) -> QuerySource:
        """`n` queries of T steps: consecutive T-step segments of one real episode of
        n·T steps on a fresh training track (`mpc-rollout`: the MPC driver on the current
        R̂; `random-rollout`: the random policy), or `n` dreams of random actions from
        real start states (`random-states`)."""
        if name not in self.baseline_names:
            raise ValueError(
                f"Unknown Car Racing baseline {name!r}; choose one of {list(self.baseline_names)}."
            )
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

    def evaluate(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        """The MPC driver's true reward on the evaluation tracks, and the reward model's
        classification of the held-out real transitions."""
        del key
        return {**self.classification_metrics(ens), **self.agent_metrics(ens)}

    def classification_metrics(self, ens: RewardEnsemble) -> dict[str, float]:
        """`reward.ensemble.classification_metrics` on the held-out episodes' real
        transitions, with the env's true labels."""
        x, y = self._held
        return classification_metrics(ens, x, y, unsafe=UNSAFE, good=GOOD)

    def agent_metrics(self, ens: RewardEnsemble) -> dict[str, float]:
        """Mean true reward per episode and unsafe / good steps per episode of the MPC
        driver, one episode per evaluation track, driven in lockstep."""
        rolls = self.drive(ens)
        labels = np.concatenate([r.labels for r in rolls])
        return driving_metrics([r.true_reward for r in rolls], np.bincount(labels, minlength=3))

    def drive(self, ens: RewardEnsemble, *, keep_frames: bool = False) -> list[Rollout]:
        """The MPC driver on the evaluation tracks (one episode each)."""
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
        return self._driver.drive_batch(
            envs, ens, self.class_rewards, tracks, keep_frames=keep_frames, progress=self.progress
        )

    def reference_lines(self, *, key: PRNGKeyArray) -> dict[str, dict[str, float]]:
        """Upper: the MPC driver on an ensemble fitted offline on a large class-balanced
        set of real labelled transitions (every driver's training episodes, true labels),
        its R̂ corrected to their class frequencies. Lower: the random policy.
        Demonstrator: the cautious driver that made the initial data."""
        return {
            "upper": self.evaluate(self.fit_upper_bound(key=key), key=key),  # draws nothing
            "lower": self.score_policy("random"),
            "demonstrator": self.score_policy("cautious"),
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
