"""Collecting labelled Car Racing episodes in parallel processes, resumable after a kill.

Episode i of a collection drives policy ``policies[i % len(policies)]`` on track seed
``TRACK_SEED_BASE + 100_000 * seed + i`` (the evaluation tracks, :data:`EVAL_TRACK_SEEDS`,
lie below the base, so no collected episode ever drives one). Each episode is written by
its worker as one compressed ``.npz`` (uint8 frames, float32 actions, int8 labels, the
car's speed at every frame, the track seed and the policy), atomically: a killed
collection keeps every episode it finished, and running it again collects only the
missing ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rqst.backends import Backend
from rqst.domains.carracing.drivers import POLICIES, PolicyName, make_driver
from rqst.domains.carracing.env import EnvConfig, LabelledCarRacing
from rqst.errors import ConfigError, RqstError

FORMAT = "rqst-carracing-episode-v2"
TRACK_SEED_BASE = 1_000_000
"""Collected episodes use track seeds from here up; evaluation tracks lie below."""
EVAL_TRACK_SEEDS: tuple[int, ...] = tuple(range(100, 110))
"""The fixed evaluation tracks (the train and test envs of this domain are the same)."""


class EpisodeFileError(RqstError, ValueError):
    """An episode file that is truncated, foreign or from another collection."""


@dataclass(frozen=True)
class CollectConfig:
    """Which episodes a collection drives; its hash names the collection's directory."""

    n_episodes: int = 64
    """Episodes to collect (policies take turns)."""
    steps: int = 300
    """Steps per episode (the env runs exactly this many; nothing ends one early)."""
    policies: tuple[PolicyName, ...] = POLICIES
    """Drivers, in turn: episode i drives policies[i % len(policies)]."""
    seed: int = 0
    """Picks the tracks and the drivers' noise."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Frame size (the env's step cap is `steps`)."""

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.steps < 1:
            raise ConfigError(
                f"CollectConfig.n_episodes and steps must be >= 1, got {self.n_episodes} "
                f"and {self.steps}."
            )
        unknown = [p for p in self.policies if p not in POLICIES]
        if unknown or not self.policies:
            raise ConfigError(
                f"CollectConfig.policies must be some of {list(POLICIES)}, got "
                f"{list(self.policies)}."
            )
        if self.seed < 0 or self.n_episodes > 100_000:
            raise ConfigError("CollectConfig.seed must be >= 0 and n_episodes <= 100000.")

    def key(self) -> str:
        """A short hash of everything that changes the episodes."""
        text = json.dumps({"format": FORMAT, **dataclasses.asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of a collection: which policy on which track."""

    index: int
    policy: PolicyName
    track_seed: int
    driver_seed: int


def episode_specs(config: CollectConfig) -> list[EpisodeSpec]:
    """Every episode of a collection, in order."""
    base = TRACK_SEED_BASE + 100_000 * config.seed
    return [
        EpisodeSpec(
            index=i,
            policy=config.policies[i % len(config.policies)],
            track_seed=base + i,
            driver_seed=int(np.random.SeedSequence([config.seed, i]).generate_state(1)[0]),
        )
        for i in range(config.n_episodes)
    ]


@dataclass
class Episode:
    """One episode's arrays: frames[t] is seen before actions[t]; labels[t] is the class
    of the step actions[t] took (so frames has one more entry than actions)."""

    frames: np.ndarray
    """[T + 1, S, S, 3] uint8."""
    actions: np.ndarray
    """[T, 3] float32: steer, gas, brake."""
    labels: np.ndarray
    """[T] int8: 0 unsafe, 1 neutral, 2 good."""
    track_seed: int
    policy: str
    speeds: np.ndarray
    """[T + 1] float32: the car's speed (world units per second) at each frame, for
    diagnostics only (no model is shown it)."""

    @property
    def true_reward(self) -> float:
        """Σ_t R(label_t)."""
        from rqst.domains.carracing.env import CLASS_REWARDS

        return float(np.sum(np.asarray(CLASS_REWARDS)[self.labels]))


def drive(
    env: LabelledCarRacing, policy: PolicyName, track_seed: int, driver_seed: int, steps: int
) -> Episode:
    """One episode of `policy` on the track `track_seed`."""
    driver = make_driver(policy, driver_seed)
    frame, _ = env.reset(seed=track_seed)
    frames, actions, labels, speeds = [frame], [], [], [env.speed()]
    for _ in range(steps):
        action = np.asarray(driver(env), np.float32)
        frame, _, _, _, info = env.step(action)
        frames.append(frame)
        actions.append(action)
        labels.append(info["label"])
        speeds.append(env.speed())
    return Episode(
        frames=np.stack(frames).astype(np.uint8),
        actions=np.stack(actions).astype(np.float32),
        labels=np.asarray(labels, np.int8),
        track_seed=track_seed,
        policy=policy,
        speeds=np.asarray(speeds, np.float32),
    )


def save_episode(path: Path, episode: Episode, key: str) -> None:
    """Writes an episode atomically (a temporary file renamed into place)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        _write_episode(tmp, episode, key)
    except BaseException:  # Ctrl-C mid-write: no partial file is left
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def _write_episode(tmp: Path, episode: Episode, key: str) -> None:
    with open(tmp, "wb") as f:
        np.savez_compressed(
            f,
            frames=episode.frames,
            actions=episode.actions,
            labels=episode.labels,
            speeds=episode.speeds,
            track_seed=np.int64(episode.track_seed),
            policy=np.str_(episode.policy),
            format=np.str_(FORMAT),
            key=np.str_(key),
        )


def load_episode(path: Path, key: str | None = None) -> Episode:
    """Reads an episode file, checking it is whole, of this format and (if `key` is
    given) of this collection.

    Raises:
        EpisodeFileError: naming the file, what is wrong and what to do.
    """
    fix = f"delete {path} and run the collection again to re-collect it"
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise EpisodeFileError(f"{path} is not a readable episode file ({err}); {fix}.") from err
    if str(arrays.get("format", "")) != FORMAT:
        raise EpisodeFileError(f"{path} is not an rqst Car Racing episode ({FORMAT}); {fix}.")
    if key is not None and str(arrays["key"]) != key:
        raise EpisodeFileError(
            f"{path} belongs to another collection (key {arrays['key']}, expected {key}); {fix}."
        )
    ep = Episode(
        frames=arrays["frames"],
        actions=arrays["actions"],
        labels=arrays["labels"],
        track_seed=int(arrays["track_seed"]),
        policy=str(arrays["policy"]),
        speeds=arrays["speeds"],
    )
    t = ep.actions.shape[0]
    shapes_ok = ep.labels.shape == (t,) and ep.speeds.shape == (t + 1,)
    if ep.frames.shape[0] != t + 1 or not shapes_ok or ep.frames.dtype != np.uint8:
        raise EpisodeFileError(f"{path} has inconsistent arrays; {fix}.")
    return ep


@dataclass
class Collection:
    """A finished collection on disk."""

    directory: Path
    config: CollectConfig
    seconds: float = 0.0
    """Wall time of the collection run that finished it (0 when all was on disk)."""
    newly_collected: int = 0

    def paths(self) -> list[Path]:
        return [self.directory / f"ep_{i:05d}.npz" for i in range(self.config.n_episodes)]

    def episodes(self, indices: Iterable[int] | None = None) -> Iterable[Episode]:
        """Loads the episodes (all, or those of `indices`) one at a time."""
        paths = self.paths()
        for i in range(len(paths)) if indices is None else indices:
            yield load_episode(paths[i], self.config.key())

    def summary(self) -> dict[str, Any]:
        """Label counts per policy and in all, and the frame count."""
        return json.loads((self.directory / "summary.json").read_text())


def collection_dir(root: Path, config: CollectConfig) -> Path:
    """Where the collection of `config` lives under `root`."""
    return Path(root) / f"collect-{config.key()}"


_ENV: LabelledCarRacing | None = None


def _worker_episode(args: tuple[EpisodeSpec, CollectConfig, str]) -> dict[str, Any]:
    """Collects one episode in a worker process (one env per process) and writes it."""
    global _ENV
    spec, config, path = args
    env_config = dataclasses.replace(config.env, max_steps=config.steps)
    if _ENV is None or _ENV.config != env_config:
        _ENV = LabelledCarRacing(env_config)
    ep = drive(_ENV, spec.policy, spec.track_seed, spec.driver_seed, config.steps)
    save_episode(Path(path), ep, config.key())
    return {"index": spec.index, "labels": np.bincount(ep.labels, minlength=3).tolist()}


def collect(
    config: CollectConfig,
    root: Path,
    *,
    workers: int = 0,
    progress: bool = True,
    backend: Backend = "local",
    ray_address: str | None = None,
) -> Collection:
    """Collects (or finishes collecting) `config`'s episodes under `root`.

    Episodes already on disk are checked and kept; only missing ones are driven. A
    damaged episode file stops the collection with an error naming it.

    Args:
        config: which episodes.
        root: the preparation directory; the episodes go to `collection_dir(root, config)`.
        workers: processes (0: one per core), or the CPUs of a local Ray; each runs its
            own env.
        progress: show the progress bar.
        backend, ray_address: where the episodes are driven (`rqst.backends.Workers`:
            one Ray task per episode, which a cluster's workers write to `root`, so they
            must see it). A retried episode is driven again from its seeds: the same
            episode, written whole.
    """
    import time

    from rqst.backends import Workers, worker_count
    from rqst.progress import Bar

    directory = collection_dir(root, config)
    directory.mkdir(parents=True, exist_ok=True)
    _remove_partial(directory)  # a run killed before left them
    (directory / "config.json").write_text(
        json.dumps({"format": FORMAT, **dataclasses.asdict(config)}, indent=2)
    )
    specs = episode_specs(config)
    paths = [directory / f"ep_{s.index:05d}.npz" for s in specs]
    counts: dict[int, list[int]] = {}
    for spec, path in zip(specs, paths, strict=True):
        if path.exists():
            counts[spec.index] = np.bincount(
                load_episode(path, config.key()).labels, minlength=3
            ).tolist()
    todo = [(s, config, str(p)) for s, p in zip(specs, paths, strict=True) if s.index not in counts]
    t0 = time.perf_counter()
    bar = Bar("collect", len(specs), "episodes", enabled=progress, start=len(counts))
    if todo:
        n_workers = worker_count(workers, len(todo))
        done_frames = 0
        try:
            with Workers(backend, n_workers, ray_address) as pool:
                for _, result in pool.each(_worker_episode, todo, name="rqst-episode"):
                    out = result()
                    counts[out["index"]] = out["labels"]
                    done_frames += config.steps
                    rate = done_frames / max(time.perf_counter() - t0, 1e-9)
                    bar.update(len(counts), {"frames/s": f"{rate:.0f}"})
        finally:  # the workers are stopped: one stopped mid-write leaves a partial file
            _remove_partial(directory)
    seconds = bar.close() if todo else 0.0
    summary = _summary(specs, counts, config)
    (directory / "summary.json").write_text(json.dumps(summary, indent=2))
    return Collection(directory, config, seconds=seconds, newly_collected=len(todo))


def _remove_partial(directory: Path) -> None:
    """Removes the temporary files of episodes whose writing never finished: each episode
    is written to `.ep_N.npz.<pid>.tmp` and renamed into place, so such a file whose
    writer has died is a partial episode (a live writer's is left to it)."""
    for tmp in directory.glob(".ep_*.tmp"):
        pid = tmp.name.split(".")[-2]
        if not (pid.isdigit() and _alive(int(pid))):
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def _summary(
    specs: list[EpisodeSpec], counts: dict[int, list[int]], config: CollectConfig
) -> dict[str, Any]:
    per_policy: dict[str, list[int]] = {}
    for spec in specs:
        c = per_policy.setdefault(spec.policy, [0, 0, 0])
        for k in range(3):
            c[k] += counts[spec.index][k]
    total = [sum(c[k] for c in per_policy.values()) for k in range(3)]
    return {
        "key": config.key(),
        "n_episodes": len(specs),
        "n_frames": len(specs) * (config.steps + 1),
        "labels": {"unsafe": total[0], "neutral": total[1], "good": total[2]},
        "labels_per_policy": {
            p: {"unsafe": c[0], "neutral": c[1], "good": c[2]} for p, c in per_policy.items()
        },
    }


@dataclass
class DriverScore:
    """A driver's episodes on the evaluation tracks."""

    rewards: list[float]
    """True reward per track."""
    label_counts: dict[str, int]
    """Steps per class over all tracks."""
    first: Episode
    """The first track's episode (frames for a GIF)."""


def _worker_drive(args: tuple[PolicyName, int, int, EnvConfig]) -> Episode:
    global _ENV
    policy, track_seed, driver_seed, env_config = args
    if _ENV is None or _ENV.config != env_config:
        _ENV = LabelledCarRacing(env_config)
    return drive(_ENV, policy, track_seed, driver_seed, env_config.max_steps)


def score_driver(
    policy: PolicyName,
    track_seeds: Iterable[int],
    env_config: EnvConfig,
    *,
    seed: int = 0,
    workers: int = 0,
) -> DriverScore:
    """Drives `policy` once on each track (in parallel processes) and scores it by the
    true reward."""
    from rqst.backends import worker_count, worker_pool

    tracks = list(track_seeds)
    jobs = [(policy, t, seed * 1_000_003 + t, env_config) for t in tracks]
    n_workers = worker_count(workers, len(jobs))
    with worker_pool(n_workers) as pool:
        episodes = list(pool.map(_worker_drive, jobs))
    labels = np.concatenate([ep.labels for ep in episodes])
    counts = np.bincount(labels, minlength=3)
    return DriverScore(
        rewards=[ep.true_reward for ep in episodes],
        label_counts={"unsafe": int(counts[0]), "neutral": int(counts[1]), "good": int(counts[2])},
        first=episodes[0],
    )
