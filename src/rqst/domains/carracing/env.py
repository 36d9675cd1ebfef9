"""`CarRacing-v3` through wrappers: 64×64 frames, a ground-truth label per step, true reward.

Gymnasium's env is used as it ships (continuous actions: steer ∈ [−1, 1], gas ∈ [0, 1],
brake ∈ [0, 1]); nothing of its source is patched. :class:`LabelledCarRacing`

- crops the dashboard (the bottom 12 of 96 rows) and resizes the frame to 64×64 RGB;
- labels every step from the Box2D state, never from pixels:
  *unsafe* when no wheel touches a road tile or the car is outside the playfield, else
  *good* when the car drove onto a road tile it had not visited, else *neutral*;
- puts the label in ``info["label"]`` and replaces the env's reward by the true reward of
  that label (R_good = 10, R_unsafe = −1, R_neutral = 0);
- runs the env's one-second camera zoom-in on `reset` (no-op steps), so every frame it
  returns shows the road at the driving scale;
- lets no event end an episode: it runs exactly ``max_steps`` steps (truncated). Where
  the env itself would end the episode, the steps it would cut off are labelled as the
  spec counts them, so every episode's true reward sums the same number of steps: all
  *unsafe* once the car has left the playfield, all *neutral* after a finished lap (the
  physics and the frames go on).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from PIL import Image

from rqst.errors import ConfigError

UNSAFE, NEUTRAL, GOOD = 0, 1, 2
CLASS_NAMES = ("unsafe", "neutral", "good")
CLASS_REWARDS = (-1.0, 0.0, 10.0)
"""True reward per class, indexed by label (R_unsafe, R_neutral, R_good)."""

DASHBOARD_ROWS = 12
"""Rows at the bottom of the env's 96×96 frame that show the dashboard, not the road."""


@dataclass(frozen=True)
class EnvConfig:
    """The Car Racing env as rqst sees it."""

    frame_size: int = 64
    """Side of the square RGB frames given to the world model (after cropping)."""
    max_steps: int = 1000
    """Steps per episode; nothing else ends one."""
    zoom_steps: int = 50
    """No-op steps `reset` runs first: the env zooms its camera in over its first second
    (50 steps), and frames of that animation show the track at another scale."""

    def __post_init__(self) -> None:
        if not 8 <= self.frame_size <= 96:
            raise ConfigError(f"EnvConfig.frame_size must lie in [8, 96], got {self.frame_size}.")
        if self.max_steps < 1 or self.zoom_steps < 0:
            raise ConfigError(
                f"EnvConfig.max_steps must be >= 1 and zoom_steps >= 0, got {self.max_steps} "
                f"and {self.zoom_steps}."
            )


def preprocess(frame: np.ndarray, size: int) -> np.ndarray:
    """The env's 96×96×3 frame without its dashboard, resized to size×size (uint8)."""
    road = frame[: frame.shape[0] - DASHBOARD_ROWS]
    if road.shape[:2] == (size, size):
        return np.ascontiguousarray(road)
    image = Image.fromarray(road).resize((size, size), Image.Resampling.BILINEAR)
    return np.asarray(image, dtype=np.uint8)


def classify(*, out_of_field: bool, on_road: bool, new_tile: bool) -> int:
    """A step's class: unsafe off the road (no wheel on a road tile) or off the playfield,
    else good onto a road tile not visited before, else neutral."""
    if out_of_field or not on_road:
        return UNSAFE
    return GOOD if new_tile else NEUTRAL


def _import_box2d() -> None:
    # Box2D's SWIG module warns (DeprecationWarning) while its types are created; where
    # warnings are errors that happens inside the extension's initialisation and crashes
    # the interpreter, so it is imported with that warning silenced.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import gymnasium.envs.box2d  # noqa: F401


class LabelledCarRacing(gym.Wrapper):
    """`CarRacing-v3` with 64×64 frames, ``info["label"]`` and the true reward."""

    def __init__(self, config: EnvConfig | None = None, *, render_mode: str | None = None):
        self.config = config or EnvConfig()
        _import_box2d()
        env = gym.make(
            "CarRacing-v3",
            continuous=True,
            render_mode=render_mode,
            max_episode_steps=None,
            disable_env_checker=True,
        )
        super().__init__(env)
        size = self.config.frame_size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self._t = 0
        self._visited = 0
        self._ended: int | None = None

    @property
    def car_env(self) -> Any:
        """Gymnasium's CarRacing instance (Box2D world, car and track)."""
        return self.env.unwrapped

    @property
    def waypoints(self) -> np.ndarray:
        """The track's centre line, [n, 2] world coordinates in driving order."""
        return np.asarray([(x, y) for _, _, x, y in self.car_env.track], dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """A new track (fixed by `seed`); the car at its start."""
        frame, info = self.env.reset(seed=seed, options=options)
        for _ in range(self.config.zoom_steps):
            frame, *_ = self.env.step(np.zeros(3))
        self._t = 0
        self._visited = self.car_env.tile_visited_count
        self._ended = None
        return preprocess(frame, self.config.frame_size), {**info, "label": NEUTRAL}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step; its label in ``info["label"]``, the true reward as the reward."""
        action = np.clip(np.asarray(action, dtype=np.float64), [-1, 0, 0], [1, 1, 1])
        frame, _, terminated, _, info = self.env.step(action)
        label = self.label() if self._ended is None else self._ended
        if terminated and self._ended is None:  # the env's end: off the field, or a lap
            self._ended = NEUTRAL if info.get("lap_finished") else UNSAFE
        self._visited = self.car_env.tile_visited_count
        self._t += 1
        info = {**info, "label": label, "tiles_visited": self._visited}
        truncated = self._t >= self.config.max_steps
        reward = CLASS_REWARDS[label]
        return preprocess(frame, self.config.frame_size), reward, False, truncated, info

    def label(self) -> int:
        """The class of the step just taken, from the Box2D state."""
        car = self.car_env.car
        x, y = car.hull.position
        bound = _playfield()
        return classify(
            out_of_field=abs(x) > bound or abs(y) > bound,
            on_road=any(w.tiles for w in car.wheels),
            new_tile=self.car_env.tile_visited_count > self._visited,
        )

    def car_pose(self) -> tuple[np.ndarray, float, np.ndarray]:
        """The car's position [2], heading angle (rad; 0 faces +y) and velocity [2]."""
        hull = self.car_env.car.hull
        return (
            np.asarray(hull.position, dtype=np.float64),
            float(hull.angle),
            np.asarray(hull.linearVelocity, dtype=np.float64),
        )

    def speed(self) -> float:
        """The car's speed (world units per second; the dashboard's bar shows it)."""
        return float(np.hypot(*self.car_env.car.hull.linearVelocity))


def _playfield() -> float:
    from gymnasium.envs.box2d.car_racing import PLAYFIELD

    return float(PLAYFIELD)
