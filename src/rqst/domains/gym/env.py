"""The real Gymnasium env of a gym task: making it, its starts, its labeller, and the
random policy's episodes (numpy, as the env steps)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from rqst.domains.gym.targets import load_function
from rqst.errors import ConfigError

StartFn = Callable[[gym.Env, np.random.Generator], np.ndarray]
LabelFn = Callable[[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]], int]


class Transitions(NamedTuple):
    """Transitions of real episodes, one row each."""

    obs: np.ndarray
    """s_t, [N, o]."""
    actions: np.ndarray
    """a_t, [N, a]."""
    next_obs: np.ndarray
    """s_{t+1}, [N, o]."""
    episode: np.ndarray
    """[N] which episode each transition belongs to."""
    rewards: np.ndarray
    """[N] the env's own reward."""

    @staticmethod
    def concat(parts: list[Transitions]) -> Transitions:
        """The parts' rows, in order; episode indices renumbered to stay distinct."""
        offset, episodes = 0, []
        for p in parts:
            episodes.append(p.episode + offset)
            offset += int(p.episode.max()) + 1 if len(p.episode) else 0
        return Transitions(
            obs=np.concatenate([p.obs for p in parts]),
            actions=np.concatenate([p.actions for p in parts]),
            next_obs=np.concatenate([p.next_obs for p in parts]),
            episode=np.concatenate(episodes),
            rewards=np.concatenate([p.rewards for p in parts]),
        )


def make_env(env_id: str) -> gym.Env:
    """The Gymnasium env `env_id`, checked to have a Box observation and a Box action.

    Raises:
        ConfigError: the id is unknown, or the spaces are not flat Boxes.
    """
    try:
        env = gym.make(env_id)
    except gym.error.Error as err:
        raise ConfigError(f"GymConfig.env {env_id!r}: {err}") from err
    for what, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            env.close()
            raise ConfigError(
                f"GymConfig.env {env_id!r} has a {space} {what} space; the gym domain needs "
                "a flat Box observation and a Box (continuous) action."
            )
    return env


class Task:
    """A task's real side: the env, its three start functions and the true labeller.

    Args:
        env_id: the Gymnasium id.
        labels: the labelling function's `module:function`.
        starts: start name → `module:function` (empty: the env's own reset).
        n_classes: how many classes the labeller may answer.
    """

    def __init__(self, env_id: str, labels: str, starts: dict[str, str], n_classes: int) -> None:
        self.env_id, self.n_classes = env_id, n_classes
        self.env = make_env(env_id)
        space = self.env.action_space
        self.action_low = np.asarray(space.low, np.float32)  # type: ignore[attr-defined]
        self.action_high = np.asarray(space.high, np.float32)  # type: ignore[attr-defined]
        self.obs_dim = int(self.env.observation_space.shape[0])  # type: ignore[index]
        self.action_dim = int(self.action_low.shape[0])
        self.label_fn: LabelFn = load_function(labels, "GymConfig.labels")  # type: ignore[assignment]
        self.labels_target = labels
        self._envs: list[gym.Env] = []
        self.starts: dict[str, StartFn | None] = {
            name: load_function(target, f"GymConfig.{name}_start") if target else None  # type: ignore[misc]
            for name, target in starts.items()
        }

    def reset(self, start: str, seed: int, env: gym.Env | None = None) -> np.ndarray:
        """Resets `env` (default: the task's own) at `seed` and moves it to a state of
        start `start`."""
        env = env or self.env
        obs, _ = env.reset(seed=seed)
        fn = self.starts[start]
        if fn is not None:
            obs = fn(env, np.random.default_rng(seed))
        return np.asarray(obs, np.float32)

    def step(
        self, action: np.ndarray, env: gym.Env | None = None
    ) -> tuple[np.ndarray, float, bool, dict[str, Any]]:
        """One step of `env` (default: the task's own) with the action clipped to its
        bounds: (obs, reward, ended, info)."""
        a = np.clip(np.asarray(action, np.float32), self.action_low, self.action_high)
        obs, reward, terminated, truncated, info = (env or self.env).step(a)
        return np.asarray(obs, np.float32), float(reward), bool(terminated or truncated), info

    def label(
        self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, info: dict[str, Any]
    ) -> int:
        """The labelling function's class index for one transition, checked.

        Raises:
            ConfigError: it gave no integer class index in range.
        """
        c = self.label_fn(obs, action, next_obs, info)
        if (
            isinstance(c, bool)
            or not isinstance(c, int | np.integer)
            or not 0 <= c < self.n_classes
        ):
            raise ConfigError(
                f"The labelling function {self.labels_target!r} returned {c!r}; it must "
                f"return a class index in 0..{self.n_classes - 1}."
            )
        return int(c)

    def envs(self, n: int) -> list[gym.Env]:
        """`n` envs of the task's id to run episodes side by side (made once, kept)."""
        while len(self._envs) < n:
            self._envs.append(make_env(self.env_id))
        return self._envs[:n]

    def random_action(self, rng: np.random.Generator) -> np.ndarray:
        """A uniform random action in the bounds."""
        return rng.uniform(self.action_low, self.action_high).astype(np.float32)

    def random_episode(
        self,
        start: str,
        seed: int,
        steps: int,
        max_hold: int,
        *,
        labelled: bool = False,
        end_at: tuple[int, ...] = (),
    ) -> tuple[Transitions, np.ndarray | None]:
        """One episode of the random policy (each uniform random action held for 1 to
        `max_hold` steps) from start `start`; with `labelled`, also each transition's
        true label (from the env's own info), and the episode ends at its first
        transition labelled one of `end_at`."""
        rng = np.random.default_rng([seed, 1])
        obs = self.reset(start, seed)
        rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = []
        labels: list[int] = []
        hold, a = 0, self.random_action(rng)
        for _ in range(steps):
            if hold == 0:
                a, hold = self.random_action(rng), int(rng.integers(1, max_hold + 1))
            hold -= 1
            nxt, reward, ended, info = self.step(a)
            rows.append((obs, a, nxt, reward))
            if labelled:
                labels.append(self.label(obs, a, nxt, info))
            obs = nxt
            if ended or (labelled and labels[-1] in end_at):
                break
        o, acts, n, r = (np.asarray(v, np.float32) for v in zip(*rows, strict=True))
        out = Transitions(o, acts, n, np.zeros(len(rows), np.int32), r)
        return out, (np.asarray(labels, np.int32) if labelled else None)

    def random_episodes(
        self, start: str, seeds: list[int], steps: int, max_hold: int, *, labelled: bool = False
    ) -> tuple[Transitions, np.ndarray | None]:
        """`random_episode` for each seed, concatenated."""
        parts = [self.random_episode(start, s, steps, max_hold, labelled=labelled) for s in seeds]
        labels = np.concatenate([p[1] for p in parts]) if labelled else None  # type: ignore[misc]
        return Transitions.concat([p[0] for p in parts]), labels
