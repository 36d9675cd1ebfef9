"""Preparing the Car Racing world model, step by step, each step cached under one directory.

DIR/collect-<key>/   the labelled episodes (:mod:`rqst.domains.carracing.collect`)
DIR/vae-<key>/       the convolutional VAE of their frames, its held-out figures and timings
DIR/vae-<key>/latents.npz   every episode's VAE posterior (mean, log-variance) per frame
DIR/rnn-<key>/       the MDN-RNN on those latents and the actions, its held-out figures
DIR/user-<key>/      the simulated user: a classifier of labelled transitions from latents
DIR/prior-<key>/     the behaviour prior π_β(a | z, h, c): the drivers' actions in the
                     MDN-RNN's states, fitted without labels, reward or driver names

Each step's directory is named by a hash of its own config and of its inputs' keys, so a
changed setting makes a new directory beside the old one and a finished step is reused.
A killed step resumes: collection keeps its finished episodes, a fit continues from the
training state it saved after its last chunk.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from rqst.domains.carracing.collect import (
    CollectConfig,
    Collection,
    collect,
    collection_dir,
    episode_specs,
)
from rqst.domains.carracing.drivers import POLICIES, PolicyName
from rqst.domains.carracing.env import CLASS_NAMES, CLASS_REWARDS, EnvConfig
from rqst.domains.carracing.model import ACTION_HIGH, ACTION_LOW, CarRnnConfig
from rqst.domains.carracing.user import (
    UserConfig,
    UserModel,
    fit_user,
    still_windows,
    transition_features,
)
from rqst.domains.carracing.user import report as user_report
from rqst.errors import ConfigError
from rqst.generative.checkpoint import saved_step
from rqst.generative.mdnrnn import MdnRnn
from rqst.generative.mdnrnn_eval import evaluate_mdnrnn
from rqst.generative.mdnrnn_train import fit_mdnrnn
from rqst.generative.policy import BehaviourPrior, PolicyConfig, evaluate_policy, fit_policy
from rqst.generative.vae import ConvVaeConfig, Vae
from rqst.generative.vae_cache import load_vae, save_vae
from rqst.generative.vae_train import evaluate_vae, fit_vae, map_batches


@dataclass(frozen=True)
class PrepareConfig:
    """Everything `rqst carracing prepare` makes, and how."""

    collect: CollectConfig = field(default_factory=CollectConfig)
    """The labelled episodes."""
    vae: ConvVaeConfig = field(default_factory=ConvVaeConfig)
    """The frames' VAE (World Models' shapes: 32-d latent, 4 convolutions)."""
    rnn: CarRnnConfig = field(default_factory=CarRnnConfig)
    """The MDN-RNN (World Models' shapes: LSTM 256, 5 Gaussians per latent dimension) and
    its speed head."""
    user: UserConfig = field(default_factory=UserConfig)
    """The simulated user of synthetic transitions."""
    prior: PolicyConfig = field(default_factory=PolicyConfig)
    """The behaviour prior the MPC driver proposes its plans from: one policy for every
    collected episode (it is not told which driver made one)."""
    prior_without: tuple[PolicyName, ...] = ()
    """Drivers whose episodes the behaviour prior is not fitted on (an ablation: e.g.
    `competent cautious`, so that no proposal learnt from a driver that keeps to the road
    at speed)."""
    held_out_every: int = 8
    """Every this-many-th episode is held out of every fit, to measure the models on."""
    probe_tracks: int = 3
    """Held-out episodes' tracks the MDN-RNN's response to held actions is measured on (at
    most as many as there are held-out episodes)."""

    def __post_init__(self) -> None:
        if self.held_out_every < 2 or self.held_out_every > self.collect.n_episodes:
            raise ConfigError(
                f"PrepareConfig.held_out_every must lie in [2, collect.n_episodes = "
                f"{self.collect.n_episodes}], got {self.held_out_every}."
            )
        if self.probe_tracks < 1:
            raise ConfigError(f"PrepareConfig.probe_tracks must be >= 1, got {self.probe_tracks}.")
        if self.rnn.latent_dim != self.vae.latent_dim:
            raise ConfigError(
                f"rnn.latent_dim ({self.rnn.latent_dim}) must equal vae.latent_dim "
                f"({self.vae.latent_dim})."
            )
        if self.rnn.seq_len > self.collect.steps:
            raise ConfigError(
                f"rnn.seq_len ({self.rnn.seq_len}) cannot exceed collect.steps "
                f"({self.collect.steps})."
            )
        unknown = set(self.prior_without) - set(self.collect.policies)
        if unknown or set(self.prior_without) >= set(self.collect.policies):
            raise ConfigError(
                f"PrepareConfig.prior_without must name some, not all, of the collected "
                f"drivers {sorted(set(self.collect.policies))}; got {list(self.prior_without)}."
            )
        if self.vae.frame_size != self.collect.env.frame_size:
            raise ConfigError(
                f"vae.frame_size ({self.vae.frame_size}) must equal collect.env.frame_size "
                f"({self.collect.env.frame_size})."
            )


EXPLORER_HEAVY: tuple[PolicyName, ...] = (*POLICIES, "explorer", "explorer")
"""The drivers of `fast` and `paper`, in turn: every driver, the explorer three times in
eight episodes (a car standing still, creeping and turning the wheel at a standstill is
rare otherwise, and without it the MDN-RNN dreams a standing car into motion)."""

PresetName = Literal["smoke", "fast", "paper"]
"""The named preparations (:data:`PRESETS`)."""

PRESETS: dict[str, PrepareConfig] = {
    "smoke": PrepareConfig(
        collect=CollectConfig(n_episodes=4, steps=60, env=EnvConfig(zoom_steps=20)),
        vae=ConvVaeConfig(
            latent_dim=8, channels=(4, 8, 16, 32), n_steps=30, steps_per_chunk=10, batch_size=8
        ),
        rnn=CarRnnConfig(latent_dim=8, hidden=16, seq_len=16, n_steps=30, steps_per_chunk=10),
        user=UserConfig(width=16, n_steps=50),
        prior=PolicyConfig(width=16, n_steps=60, steps_per_chunk=20, batch_size=64),
        held_out_every=4,
        probe_tracks=1,
    ),
    "fast": PrepareConfig(
        collect=CollectConfig(n_episodes=80, steps=400, policies=EXPLORER_HEAVY),
        vae=ConvVaeConfig(n_steps=1200, steps_per_chunk=100),
        rnn=CarRnnConfig(n_steps=2000, speed_weight=1.0),
        held_out_every=7,
    ),
    "paper": PrepareConfig(
        collect=CollectConfig(n_episodes=160, steps=1000, policies=EXPLORER_HEAVY),
        vae=ConvVaeConfig(n_steps=6000, steps_per_chunk=200),
        rnn=CarRnnConfig(n_steps=6000, steps_per_chunk=200, speed_weight=1.0),
        held_out_every=7,
    ),
}
"""`smoke`: the pipeline in about a minute (tiny nets), for tests. `fast`: World Models'
shapes on enough data for a usable model. `paper`: more data and longer fits. Both hold
out every 7th episode, so the held-out episodes take in every one of the six drivers."""


def _key(*parts: Any) -> str:
    def plain(p: Any) -> Any:
        if dataclasses.is_dataclass(p) and not isinstance(p, type):
            return dataclasses.asdict(p)
        return p

    text = json.dumps([plain(p) for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def split(config: PrepareConfig) -> tuple[list[int], list[int]]:
    """Indices of the training and the held-out episodes."""
    held = list(range(config.held_out_every - 1, config.collect.n_episodes, config.held_out_every))
    train = [i for i in range(config.collect.n_episodes) if i not in set(held)]
    return train, held


def collected(config: PrepareConfig, root: Path) -> Collection:
    """The collection a finished `fit_vae_step` has already collected and checked (its
    episode files are checked again as they are loaded)."""
    return Collection(collection_dir(root, config.collect), config.collect)


def episode_frames(collection: Collection, indices: list[int]) -> np.ndarray:
    """The frames of those episodes, flattened: [N, S·S·3] uint8."""
    frames = [ep.frames.reshape(len(ep.frames), -1) for ep in collection.episodes(indices)]
    return np.concatenate(frames)


M = TypeVar("M")


@dataclass
class StepResult(Generic[M]):
    """What a fit step made: its directory, its model, the held-out figures and timings
    it wrote to `metrics.json`, and whether it was reused from an earlier run."""

    directory: Path
    model: M
    metrics: dict[str, Any]
    reused: bool


def vae_dir(root: Path, config: PrepareConfig) -> Path:
    return Path(root) / f"vae-{_key(config.vae, config.collect.key(), config.held_out_every)}"


def fit_vae_step(config: PrepareConfig, root: Path, *, progress: bool = True) -> StepResult[Vae]:
    """Fits (or loads) the VAE on the training episodes' frames; collects them first if
    needed. Reports held-out −ELBO terms and per-pixel reconstruction error."""
    from rqst.progress import Bar

    collection = collect(config.collect, root, progress=progress)
    directory = vae_dir(root, config)
    weights = directory / "vae.eqx"
    fingerprint = f"collect-{config.collect.key()}-held{config.held_out_every}"
    if weights.exists() and (directory / "metrics.json").exists():
        vae = load_vae(weights, config.vae, fingerprint)
        metrics = json.loads((directory / "metrics.json").read_text())
        return StepResult(directory, vae, metrics, reused=True)
    directory.mkdir(parents=True, exist_ok=True)
    train_idx, held_idx = split(config)
    t0 = time.perf_counter()
    frames = episode_frames(collection, train_idx)
    t_load = time.perf_counter() - t0
    state = directory / "train-state.eqx"
    resumed = saved_step(state)
    bar = Bar("fit-vae", config.vae.n_steps, "steps", enabled=progress, start=resumed)

    def report(step: int, m: Any) -> None:
        rate = (step - resumed) * config.vae.batch_size / max(m["elapsed_s"], 1e-9)
        bar.update(step, {"frames/s": f"{rate:.0f}", "loss": f"{m['loss']:.1f}"})

    t1 = time.perf_counter()
    vae, history = fit_vae(
        frames,
        config.vae,
        key=jax.random.key(config.vae.seed),
        progress=report,
        checkpoint=state,
    )
    t_fit = time.perf_counter() - t1
    bar.close()
    save_vae(weights, vae, config.vae, fingerprint)
    t2 = time.perf_counter()
    held = episode_frames(collection, held_idx)
    held_out = evaluate_vae(vae, held, key=jax.random.key(1), batch_size=256)
    held_out["pixel_mae"] = reconstruction_error(vae, held)
    metrics = {
        "held_out": held_out,
        "train_frames": len(frames),
        "held_out_frames": len(held),
        "final_train_loss": float(np.mean(history["loss"][-50:])),
        "seconds": {
            "load_frames": t_load,
            "fit": t_fit,
            "evaluate": time.perf_counter() - t2,
        },
        "fit_steps_resumed_from": resumed,
    }
    (directory / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return StepResult(directory, vae, metrics, reused=False)


def reconstruction_error(vae: Vae, frames: np.ndarray, batch_size: int = 256) -> float:
    """Mean absolute error per pixel channel (in [0, 1] units) of the decoded mean latent."""

    @eqx.filter_jit
    def err(v: Vae, x: Any) -> Any:
        x = x.astype(jnp.float32) / 255.0
        recon = jax.vmap(lambda xi: v.decode(v.encode(xi)))(x)
        return jnp.mean(jnp.abs(recon - x), axis=1)

    return float(np.mean(map_batches(lambda b, i: err(vae, b), frames, batch_size)))


@dataclass
class Latents:
    """Every episode's VAE posterior per frame, with its actions and labels."""

    mu: np.ndarray
    """[E, T + 1, d]"""
    logvar: np.ndarray
    """[E, T + 1, d]"""
    actions: np.ndarray
    """[E, T, 3]"""
    labels: np.ndarray
    """[E, T]"""
    speeds: np.ndarray
    """[E, T + 1] the car's speed at every frame (diagnostics and the speed head only)."""


@eqx.filter_jit
def posterior(vae: Vae, frames: Any) -> tuple[Any, Any]:
    """The VAE posterior (mean, log-variance) of flattened uint8 frames [B, S·S·3]."""
    return jax.vmap(vae.encode_dist)(frames.astype(jnp.float32) / 255.0)


def encode_episodes(
    vae: Vae, collection: Collection, directory: Path, batch_size: int = 256
) -> tuple[Latents, float]:
    """Encodes every episode once (cached as `latents.npz` beside the VAE); returns the
    latents and the seconds spent encoding (0 when cached)."""

    path = directory / "latents.npz"
    if path.exists():
        with np.load(path) as z:
            return Latents(z["mu"], z["logvar"], z["actions"], z["labels"], z["speeds"]), 0.0
    t0 = time.perf_counter()

    mus, logvars, actions, labels, speeds = [], [], [], [], []
    for ep in collection.episodes():
        mu, logvar = map_batches(
            lambda b, i: posterior(vae, b), ep.frames.reshape(len(ep.frames), -1), batch_size
        )
        mus.append(mu)
        logvars.append(logvar)
        actions.append(ep.actions)
        labels.append(ep.labels)
        speeds.append(ep.speeds)
    latents = Latents(
        np.stack(mus), np.stack(logvars), np.stack(actions), np.stack(labels), np.stack(speeds)
    )
    tmp = directory / "latents.tmp.npz"
    np.savez(tmp, **dataclasses.asdict(latents))
    tmp.replace(path)
    return latents, time.perf_counter() - t0


ACTION_PROBES: dict[str, tuple[float, float, float]] = {
    "gas": (0.0, 1.0, 0.0),
    "brake": (0.0, 0.0, 1.0),
    "coast": (0.0, 0.0, 0.0),
    "left": (-1.0, 0.5, 0.0),
    "right": (1.0, 0.5, 0.0),
    "wheel": (1.0, 0.0, 0.0),
    "gas+brake": (0.0, 1.0, 1.0),
}
"""Actions (steer, gas, brake) held from a reset state to probe the MDN-RNN's response."""


def action_response(
    vae: Vae,
    rnn: MdnRnn,
    env_config: EnvConfig,
    track_seeds: list[int],
    horizon: int = 50,
) -> dict[str, dict[str, float]]:
    """How the MDN-RNN's dreams answer held actions, against the real env's.

    From the reset state of each track each probe of :data:`ACTION_PROBES` is held for
    `horizon` steps, in the real env (its frames encoded) and in the dream (the mixture
    mean, from the encoded first frame, LSTM state from zeros, as a query starts). Per
    probe: `real` and `dream`, the mean distance ‖z_H − z_0‖ the latents moved (a car
    standing at the start line moves ~0 under "coast", "brake", "wheel" (steering without
    pedals) and "gas+brake" (a full brake holds the wheels)); `mse`, the squared
    error of the dream at step H per latent dimension; `hold_mse`, that of holding z_0.
    A dream that moves under brake and not under gas has learned the drivers' habits
    (they brake only when fast), not the car.
    """

    from rqst.domains.carracing.env import LabelledCarRacing
    from rqst.domains.carracing.model import WorldModel

    env = LabelledCarRacing(dataclasses.replace(env_config, max_steps=horizon))

    @eqx.filter_jit
    def dream(m: MdnRnn, z0: Any, actions: Any) -> Any:
        h0, c0 = m.initial_state()
        world = WorldModel(m, jnp.concatenate([z0, h0, c0])[None])
        return world.rollout(world.starts[0], actions)[:, : m.latent_dim]

    out: dict[str, dict[str, float]] = {}
    for name, probe in ACTION_PROBES.items():
        action = np.asarray(probe, np.float32)
        rows = []
        for seed in track_seeds:
            first, _ = env.reset(seed=seed)
            frames = [first] + [env.step(action)[0] for _ in range(horizon)]
            flat = jnp.asarray(np.stack(frames).reshape(horizon + 1, -1))
            z = np.asarray(posterior(vae, flat)[0])
            zs = np.asarray(dream(rnn, jnp.asarray(z[0]), jnp.tile(action, (horizon, 1))))
            rows.append(
                [
                    np.linalg.norm(z[-1] - z[0]),
                    np.linalg.norm(zs[-1] - z[0]),
                    np.mean((zs[-1] - z[-1]) ** 2),
                    np.mean((z[0] - z[-1]) ** 2),
                ]
            )
        real, dreamt, mse, hold = np.mean(rows, axis=0)
        out[name] = {
            "real": float(real),
            "dream": float(dreamt),
            "mse": float(mse),
            "hold_mse": float(hold),
        }
    env.close()
    return out


def speed_probe(
    rnn: MdnRnn, latents: Latents, train_idx: list[int], held_idx: list[int]
) -> dict[str, float]:
    """How well the car's speed can be read linearly from the reward model's input: R² on
    the held-out episodes of a ridge regression fitted on the training episodes, from
    [z, c, h] (`zch`, the input), from h alone (`h`) and from z alone (`z`: the cropped
    frame, a control). Each transition's input is after the step, so it is matched with
    the speed at the frame the step reaches."""
    from rqst.domains.carracing.model import real_states

    def rows(indices: list[int]) -> tuple[np.ndarray, np.ndarray]:
        x = [
            np.asarray(
                real_states(rnn, jnp.asarray(latents.mu[i]), jnp.asarray(latents.actions[i]))[0]
            )
            for i in indices
        ]
        return np.concatenate(x), np.concatenate([latents.speeds[i][1:] for i in indices])

    x, y = rows(train_idx)
    hx, hy = rows(held_idx)
    d, hid = rnn.latent_dim, rnn.lstm.hidden
    columns = {"zch": slice(0, d + 2 * hid), "h": slice(d + hid, d + 2 * hid), "z": slice(0, d)}
    return {name: ridge_r2(x[:, c], y, hx[:, c], hy) for name, c in columns.items()}


def ridge_r2(
    x: np.ndarray, y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, alpha: float = 1.0
) -> float:
    """R² on (test_x, test_y) of ridge regression fitted on (x, y), inputs standardised by
    the fitting set's mean and deviation."""
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    a = np.concatenate([(x - mean) / std, np.ones((len(x), 1))], axis=1)
    reg = alpha * np.eye(a.shape[1])
    reg[-1, -1] = 0.0
    w = np.linalg.solve(a.T @ a + reg, a.T @ y)
    b = np.concatenate([(test_x - mean) / std, np.ones((len(test_x), 1))], axis=1)
    residual = np.sum((b @ w - test_y) ** 2)
    return float(1.0 - residual / max(np.sum((test_y - test_y.mean()) ** 2), 1e-12))


def rnn_dir(root: Path, config: PrepareConfig) -> Path:
    return Path(root) / f"rnn-{_key(config.rnn, vae_dir(root, config).name)}"


def fit_rnn_step(config: PrepareConfig, root: Path, *, progress: bool = True) -> StepResult[MdnRnn]:
    """Fits (or loads) the MDN-RNN on the training episodes' latents and actions (fitting
    the VAE first if needed); held-out NLL against the references."""
    from rqst.generative.checkpoint import load_model, save_model
    from rqst.progress import Bar

    vae_step = fit_vae_step(config, root, progress=progress)
    directory = rnn_dir(root, config)
    weights, meta = (
        directory / "mdnrnn.eqx",
        {"config": dataclasses.asdict(config.rnn), "vae": vae_step.directory.name},
    )
    like = MdnRnn(config.rnn, key=jax.random.key(0))
    if weights.exists() and (directory / "metrics.json").exists():
        model = load_model(weights, like, meta)
        metrics = json.loads((directory / "metrics.json").read_text())
        return StepResult(directory, model, metrics, reused=True)
    directory.mkdir(parents=True, exist_ok=True)
    collection = collected(config, root)
    latents, t_encode = encode_episodes(vae_step.model, collection, vae_step.directory)
    train_idx, held_idx = split(config)
    state = directory / "train-state.eqx"
    resumed = saved_step(state)
    bar = Bar("fit-rnn", config.rnn.n_steps, "steps", enabled=progress, start=resumed)

    def report(step: int, m: Any) -> None:
        rate = (step - resumed) * config.rnn.batch_size / max(m["elapsed_s"], 1e-9)
        bar.update(step, {"sequences/s": f"{rate:.1f}", "nll": f"{m['nll']:.3f}"})

    t0 = time.perf_counter()
    model, history = fit_mdnrnn(
        latents.mu[train_idx],
        latents.logvar[train_idx],
        latents.actions[train_idx],
        config.rnn,
        aux_target=latents.speeds[train_idx],
        progress=report,
        checkpoint=state,
    )
    t_fit = time.perf_counter() - t0
    bar.close()
    save_model(weights, model, meta)
    t1 = time.perf_counter()
    held_out = evaluate_mdnrnn(
        model, latents.mu[held_idx], latents.actions[held_idx], latents.mu[train_idx]
    )
    specs = episode_specs(config.collect)
    probe_tracks = [specs[i].track_seed for i in held_idx[: config.probe_tracks]]
    metrics = {
        "held_out": held_out,
        "action_response": action_response(
            vae_step.model, model, config.collect.env, probe_tracks, min(50, config.collect.steps)
        ),
        "speed_probe": speed_probe(model, latents, train_idx, held_idx),
        "train_episodes": len(train_idx),
        "held_out_episodes": len(held_idx),
        "final_train_nll": float(np.mean(history["nll"][-50:])),
        "seconds": {"encode": t_encode, "fit": t_fit, "evaluate": time.perf_counter() - t1},
        "fit_steps_resumed_from": resumed,
    }
    (directory / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return StepResult(directory, model, metrics, reused=False)


def fit_rnn_seeds(
    config: PrepareConfig, root: Path, seeds: Sequence[int], *, progress: bool = True
) -> list[StepResult[MdnRnn]]:
    """Further MDN-RNNs on the same latents, one fitted (or loaded) at each of `seeds`
    beside the preset's own (a world-model ensemble: `DriverConfig.disagreement`)."""
    return [
        fit_rnn_step(
            dataclasses.replace(config, rnn=dataclasses.replace(config.rnn, seed=seed)),
            root,
            progress=progress,
        )
        for seed in seeds
    ]


def user_dir(root: Path, config: PrepareConfig) -> Path:
    return Path(root) / f"user-{_key(config.user, vae_dir(root, config).name)}"


def _features(latents: Latents, indices: list[int], context: int) -> tuple[Any, Any]:

    feats = [np.asarray(transition_features(jnp.asarray(latents.mu[i]), context)) for i in indices]
    return np.concatenate(feats), np.concatenate([latents.labels[i] for i in indices])


def fit_user_step(
    config: PrepareConfig, root: Path, *, progress: bool = True
) -> StepResult[UserModel]:
    """Fits (or loads) the simulated user on the training episodes' labelled transitions
    (from VAE latents, as a person would see them decoded); held-out confusion matrix."""
    from rqst.generative.checkpoint import load_model, save_model

    vae_step = fit_vae_step(config, root, progress=progress)
    directory = user_dir(root, config)
    weights = directory / "user.eqx"
    meta = {"config": dataclasses.asdict(config.user), "vae": vae_step.directory.name}
    n_classes = len(CLASS_NAMES)
    in_dim = config.user.context * config.vae.latent_dim
    if weights.exists() and (directory / "metrics.json").exists():
        like = UserModel(in_dim, n_classes, config.user, key=jax.random.key(0))
        model = load_model(weights, like, meta)
        return StepResult(
            directory, model, json.loads((directory / "metrics.json").read_text()), True
        )
    directory.mkdir(parents=True, exist_ok=True)
    collection = collected(config, root)
    latents, _ = encode_episodes(vae_step.model, collection, vae_step.directory)
    train_idx, held_idx = split(config)
    x, y = _features(latents, train_idx, config.user.context)
    sx, sy = still_windows(
        x, y, config.user.context, config.user.still_examples, seed=config.user.seed
    )
    t0 = time.perf_counter()
    model, losses = fit_user(
        np.concatenate([x, sx]), np.concatenate([y, sy]), n_classes, config.user
    )
    t_fit = time.perf_counter() - t0
    save_model(weights, model, meta)
    hx, hy = _features(latents, held_idx, config.user.context)
    held = user_report(
        model, hx, hy, [len(latents.labels[i]) for i in held_idx], CLASS_NAMES, CLASS_REWARDS
    )
    train = user_report(
        model, x, y, [len(latents.labels[i]) for i in train_idx], CLASS_NAMES, CLASS_REWARDS
    )
    metrics = {
        "held_out_accuracy": held["accuracy"],
        "held_out_confusion": {
            "classes": list(CLASS_NAMES),
            "rows_true_cols_predicted": held["confusion"],
        },
        "held_out": held,
        "train_accuracy": train["accuracy"],
        "train_transitions": len(y),
        "train_counts": np.bincount(y, minlength=n_classes).tolist(),
        "final_train_loss": float(np.mean(losses[-100:])),
        "seconds": {"fit": t_fit},
    }
    (directory / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return StepResult(directory, model, metrics, reused=False)


def prior_dir(root: Path, config: PrepareConfig) -> Path:
    key = _key(config.prior, list(config.prior_without), rnn_dir(root, config).name)
    return Path(root) / f"prior-{key}"


def driver_of(config: PrepareConfig, episode: int) -> str:
    """Which scripted driver made a collected episode (for reports and ablations only:
    no model is told it)."""
    policies = config.collect.policies
    return policies[episode % len(policies)]


def prior_data(
    rnn: MdnRnn, latents: Latents, indices: list[int]
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The behaviour prior's transitions of each of those episodes: each step's state
    [z_t, h_t, c_t] (the LSTM advanced on the real latents and actions, as the driver
    advances it) and the action a_t taken there."""
    from rqst.domains.carracing.model import real_states

    states = eqx.filter_jit(real_states)  # one compile for the episodes' common length
    out = {}
    for i in indices:
        _, s = states(rnn, jnp.asarray(latents.mu[i]), jnp.asarray(latents.actions[i]))
        out[i] = np.asarray(s[:-1]), np.asarray(latents.actions[i], np.float32)
    return out


def _stack(data: dict[int, tuple[np.ndarray, np.ndarray]], indices: list[int]):
    return tuple(np.concatenate([data[i][k] for i in indices]) for k in (0, 1))


def load_prior(path: Path, state_dim: int, config: PolicyConfig, meta: dict[str, Any]) -> Any:
    from rqst.generative.checkpoint import load_model

    like = BehaviourPrior(state_dim, ACTION_LOW, ACTION_HIGH, config, key=jax.random.key(0))
    return load_model(path, like, meta)


def fit_prior_step(
    config: PrepareConfig, root: Path, *, progress: bool = True
) -> StepResult[BehaviourPrior]:
    """Fits (or loads) the behaviour prior π_β(a | z, h, c) on the training episodes'
    states and actions (fitting the MDN-RNN first if needed), without labels, reward or
    which driver made an episode; held-out −log π_β and action error, overall and per
    driver."""
    from rqst.generative.checkpoint import save_model
    from rqst.progress import Bar

    rnn_step = fit_rnn_step(config, root, progress=progress)
    rnn = rnn_step.model
    directory = prior_dir(root, config)
    weights = directory / "prior.eqx"
    meta = {
        "config": dataclasses.asdict(config.prior),
        "without": list(config.prior_without),
        "rnn": rnn_step.directory.name,
    }
    state_dim = rnn.latent_dim + 2 * rnn.lstm.hidden
    if weights.exists() and (directory / "metrics.json").exists():
        model = load_prior(weights, state_dim, config.prior, meta)
        metrics = json.loads((directory / "metrics.json").read_text())
        return StepResult(directory, model, metrics, reused=True)
    directory.mkdir(parents=True, exist_ok=True)
    vae_step = fit_vae_step(config, root, progress=False)
    latents, _ = encode_episodes(vae_step.model, collected(config, root), vae_step.directory)
    train_idx, held_idx = split(config)
    used = [i for i in train_idx if driver_of(config, i) not in config.prior_without]
    t0 = time.perf_counter()
    x, a = _stack(prior_data(rnn, latents, used), used)
    t_data = time.perf_counter() - t0
    state = directory / "train-state.eqx"
    resumed = saved_step(state)
    bar = Bar("fit-prior", config.prior.n_steps, "steps", enabled=progress, start=resumed)

    def report(step: int, m: Any) -> None:
        bar.update(step, {"nll": f"{m['nll']:.3f}"})

    t1 = time.perf_counter()
    model, history = fit_policy(
        x, a, ACTION_LOW, ACTION_HIGH, config.prior, progress=report, checkpoint=state
    )
    t_fit = time.perf_counter() - t1
    bar.close()
    save_model(weights, model, meta)
    t2 = time.perf_counter()
    held = prior_data(rnn, latents, held_idx)
    hx, ha = _stack(held, held_idx)
    per_driver = {}
    for name in dict.fromkeys(driver_of(config, i) for i in held_idx):
        eps = [i for i in held_idx if driver_of(config, i) == name]
        per_driver[name] = evaluate_policy(model, *_stack(held, eps))
    metrics = {
        "held_out": evaluate_policy(model, hx, ha),
        "held_out_per_driver": per_driver,
        "train_transitions": len(x),
        "train_episodes": len(used),
        "without": list(config.prior_without),
        "final_train_nll": float(np.mean(history["nll"][-100:])),
        "seconds": {"data": t_data, "fit": t_fit, "evaluate": time.perf_counter() - t2},
        "fit_steps_resumed_from": resumed,
    }
    (directory / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return StepResult(directory, model, metrics, reused=False)
