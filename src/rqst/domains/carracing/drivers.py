"""Scripted drivers that steer by the track's waypoints (the env exposes them).

Each driver maps the env's Box2D state (car pose and waypoints) to an action; they make
the off-policy data the world model is fitted on and the labelled demonstration that
starts ReQueST. ``competent`` drives the centre line at racing speed; ``cautious`` drives it
slowly; ``random`` holds random actions for random spells (so it leaves the road, stops
and spins); ``noisy`` is the competent driver with steering noise and occasional swerves
off the road, after which it steers back (off-road driving and recoveries); ``pedals``
steers like the competent driver but holds random gas and brake, whatever the car's speed
(without it every pedal in the data is a function of the speed, and the MDN-RNN cannot
learn what gas or brake does: the scripted drivers brake only when fast and press full
gas only when slow); ``explorer`` steers like the competent driver but shows what the
pedals and the wheel do at every speed: it idles at the reset and stops on the road,
drives stop-and-go at low speed, cruises at random target speeds, and holds steering
offsets from the road's direction for several steps (the other on-road drivers never
stand still and always steer by pure pursuit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from rqst.domains.carracing.env import LabelledCarRacing
from rqst.errors import ConfigError

PolicyName = Literal["competent", "cautious", "random", "noisy", "pedals", "explorer"]
POLICIES: tuple[PolicyName, ...] = (
    "competent",
    "cautious",
    "random",
    "noisy",
    "pedals",
    "explorer",
)


class Driver(Protocol):
    """A policy of the real env: an action [steer, gas, brake] from the env's state."""

    def __call__(self, env: LabelledCarRacing) -> np.ndarray: ...


@dataclass
class WaypointDriver:
    """Pure pursuit of a point `lookahead` waypoints ahead, at a target speed."""

    target_speed: float
    """Speed to hold (world units per second; the competent driver's is ~3× the cautious)."""
    lookahead: int = 4
    """How many waypoints ahead of the nearest one the car aims at."""
    steer_gain: float = 2.0
    """Steering per radian of heading error (clipped to [−1, 1])."""
    corner_speed: float | None = None
    """If set, the target speed falls towards this before sharp corners (how sharp: the
    turn of the track over the next `preview` waypoints)."""
    preview: int = 12

    def steer_and_speed(self, env: LabelledCarRacing) -> tuple[float, float, int]:
        """Steering towards the pursuit point, the car's speed and its nearest waypoint."""
        pos, angle, vel = env.car_pose()
        points = env.waypoints
        nearest = int(np.argmin(np.sum((points - pos) ** 2, axis=1)))
        target = points[(nearest + self.lookahead) % len(points)]
        dx, dy = target - pos
        # Heading 0 faces +y; the bearing of the target in the same convention.
        error = _wrap(np.arctan2(-dx, dy) - angle)
        steer = float(np.clip(-self.steer_gain * error, -1.0, 1.0))
        return steer, float(np.hypot(*vel)), nearest

    def target_at(self, env: LabelledCarRacing, nearest: int) -> float:
        """The speed to hold from waypoint `nearest`: lower before sharp turns."""
        if self.corner_speed is None:
            return self.target_speed
        points = env.waypoints
        idx = (nearest + np.arange(self.preview + 1)) % len(points)
        seg = np.diff(points[idx], axis=0)
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        turn = abs(_wrap(float(np.sum([_wrap(h) for h in np.diff(heading)]))))
        sharpness = min(turn / (np.pi / 2), 1.0)
        return self.target_speed + sharpness * (self.corner_speed - self.target_speed)

    def __call__(self, env: LabelledCarRacing) -> np.ndarray:
        steer, speed, nearest = self.steer_and_speed(env)
        return _speed_control(steer, speed, self.target_at(env, nearest))


@dataclass
class RandomDriver:
    """Random actions, each held for a random spell of steps."""

    rng: np.random.Generator
    min_hold: int = 5
    max_hold: int = 30
    _action: np.ndarray | None = None
    _left: int = 0

    def __call__(self, env: LabelledCarRacing) -> np.ndarray:
        if self._left <= 0 or self._action is None:
            steer = self.rng.uniform(-1, 1)
            gas = self.rng.uniform(0, 1)
            brake = self.rng.uniform(0, 1) if self.rng.random() < 0.15 else 0.0
            self._action = np.array([steer, gas, brake])
            self._left = int(self.rng.integers(self.min_hold, self.max_hold + 1))
        self._left -= 1
        return self._action


@dataclass
class NoisyDriver:
    """The competent driver with steering noise and swerves: with probability
    `swerve_prob` per step it holds a random hard steer for 10–25 steps, then steers back
    to the road at the cautious speed and resumes."""

    base: WaypointDriver
    rng: np.random.Generator
    noise: float = 0.2
    swerve_prob: float = 0.006
    recover_speed: float = 15.0
    _swerve: np.ndarray | None = None
    _left: int = 0

    def __call__(self, env: LabelledCarRacing) -> np.ndarray:
        if self._left <= 0 and self.rng.random() < self.swerve_prob:
            side = self.rng.choice([-1.0, 1.0])
            steer = side * self.rng.uniform(0.5, 1.0)
            self._swerve = np.array([steer, self.rng.uniform(0.2, 0.8), 0.0])
            self._left = int(self.rng.integers(10, 26))
        if self._left > 0 and self._swerve is not None:
            self._left -= 1
            return self._swerve
        steer, speed, nearest = _noisy_steer(self.base, env, self.noise, self.rng)
        on_road = any(w.tiles for w in env.car_env.car.wheels)
        target = self.base.target_at(env, nearest) if on_road else self.recover_speed
        return _speed_control(steer, speed, target)


@dataclass
class PedalsDriver:
    """The competent driver's steering (with noise) under random pedals: each spell of
    `min_hold`–`max_hold` steps holds one of full-range gas, a brake, coasting, or gas and
    brake together, drawn independently of the car's speed and of the road."""

    base: WaypointDriver
    rng: np.random.Generator
    noise: float = 0.1
    min_hold: int = 5
    max_hold: int = 40
    _pedals: np.ndarray | None = None
    _left: int = 0

    def __call__(self, env: LabelledCarRacing) -> np.ndarray:
        if self._left <= 0 or self._pedals is None:
            kind = self.rng.choice(4, p=[0.45, 0.2, 0.2, 0.15])
            gas = self.rng.uniform(0.3, 1.0) if kind in (0, 3) else 0.0
            brake = self.rng.uniform(0.2, 1.0) if kind in (1, 3) else 0.0
            self._pedals = np.array([gas, brake])
            self._left = int(self.rng.integers(self.min_hold, self.max_hold + 1))
        self._left -= 1
        steer, _, _ = _noisy_steer(self.base, env, self.noise, self.rng)
        return np.array([steer, *self._pedals])


ExplorerMode = Literal["idle", "stop-and-go", "cruise", "offset"]
EXPLORER_MODES: tuple[ExplorerMode, ...] = ("idle", "stop-and-go", "cruise", "offset")


@dataclass
class ExplorerDriver:
    """The competent driver's steering under spells of `min_hold`–`max_hold` steps, each
    one of :data:`EXPLORER_MODES` (drawn with `mode_probs`):

    - ``idle``: brake to a stop, then stand still (brake, nothing, or gas with a full
      brake held), half the time with the wheel turned at random, re-drawn every 5–20
      steps (a standing car does not turn; the other drivers never show it);
    - ``stop-and-go``: pulses of 3–10 steps of gas then of brake or coasting, at low speed;
    - ``cruise``: hold a target speed drawn from [`min_speed`, `max_speed`];
    - ``offset``: cruise while a steering offset of 0.2–0.8 (either side) is added to
      pure pursuit, so the car departs from the road's direction and comes back.

    Every episode begins with an idle spell of 0–`max_start_idle` steps at the reset.
    """

    base: WaypointDriver
    rng: np.random.Generator
    min_hold: int = 10
    max_hold: int = 60
    max_start_idle: int = 60
    min_speed: float = 5.0
    max_speed: float = 70.0
    mode_probs: tuple[float, float, float, float] = (0.2, 0.2, 0.35, 0.25)
    mode: ExplorerMode = "idle"
    _left: int = -1
    _target: float = 0.0
    _offset: float = 0.0
    _idle_pedals: tuple[float, float] = (0.0, 0.0)
    _turns_wheel: bool = False
    _wheel: float | None = None
    _wheel_left: int = 0
    _pulse_left: int = 0
    _pulse_gas: bool = True

    def _idle(self) -> None:
        kind = int(self.rng.integers(3))
        gas = float(self.rng.uniform(0.2, 1.0)) if kind == 2 else 0.0
        brake = float(self.rng.uniform(0.3, 1.0)) if kind == 0 else (1.0 if kind == 2 else 0.0)
        self._idle_pedals = (gas, brake)
        self._wheel, self._wheel_left = None, 0
        self._turns_wheel = bool(self.rng.random() < 0.5)

    def _new_spell(self) -> None:
        self.mode = EXPLORER_MODES[int(self.rng.choice(4, p=self.mode_probs))]
        self._left = int(self.rng.integers(self.min_hold, self.max_hold + 1))
        self._target = float(self.rng.uniform(self.min_speed, self.max_speed))
        self._offset = float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.2, 0.8))
        self._idle()
        self._pulse_left = 0

    def _idle_steer(self, steer: float) -> float:
        if not self._turns_wheel:
            return steer
        if self._wheel is None or self._wheel_left <= 0:
            self._wheel = float(self.rng.uniform(-1.0, 1.0))
            self._wheel_left = int(self.rng.integers(5, 21))
        self._wheel_left -= 1
        return self._wheel

    def __call__(self, env: LabelledCarRacing) -> np.ndarray:
        if self._left < 0:  # the idle spell at the reset
            self.mode = "idle"
            self._left = int(self.rng.integers(0, self.max_start_idle + 1))
            self._idle()
        if self._left == 0:
            self._new_spell()
        self._left -= 1
        steer, speed, nearest = self.base.steer_and_speed(env)
        if self.mode == "idle":
            if speed > 1.0:
                return np.array([steer, 0.0, 1.0])
            return np.array([self._idle_steer(steer), *self._idle_pedals])
        if self.mode == "stop-and-go":
            if self._pulse_left <= 0:
                self._pulse_gas = not self._pulse_gas
                self._pulse_left = int(self.rng.integers(3, 11))
            self._pulse_left -= 1
            if self._pulse_gas and speed < 25.0:
                return np.array([steer, float(self.rng.uniform(0.2, 0.7)), 0.0])
            brake = 0.0 if self.rng.random() < 0.5 else float(self.rng.uniform(0.3, 1.0))
            return np.array([steer, 0.0, brake])
        target = min(self._target, self.base.target_at(env, nearest))
        if self.mode == "offset":
            steer = float(np.clip(steer + self._offset, -1.0, 1.0))
        return _speed_control(steer, speed, target)


def make_driver(name: PolicyName, seed: int) -> Driver:
    """A fresh driver (drivers keep state, e.g. a held action): one per episode."""
    rng = np.random.default_rng(seed)
    if name == "competent":
        return _competent()
    if name == "cautious":
        return WaypointDriver(target_speed=CAUTIOUS_SPEED)
    if name == "random":
        return RandomDriver(rng)
    if name == "noisy":
        return NoisyDriver(_competent(), rng)
    if name == "pedals":
        return PedalsDriver(_competent(), rng)
    if name == "explorer":
        return ExplorerDriver(_competent(), rng)
    raise ConfigError(f"Unknown driver {name!r}; choose one of {list(POLICIES)}.")


COMPETENT_SPEED = 80.0
CORNER_SPEED = 35.0
CAUTIOUS_SPEED = 15.0


def _competent() -> WaypointDriver:
    return WaypointDriver(target_speed=COMPETENT_SPEED, corner_speed=CORNER_SPEED)


def _noisy_steer(
    base: WaypointDriver, env: LabelledCarRacing, noise: float, rng: np.random.Generator
) -> tuple[float, float, int]:
    """`base.steer_and_speed` with Gaussian noise of scale `noise` on the steering."""
    steer, speed, nearest = base.steer_and_speed(env)
    return float(np.clip(steer + noise * rng.standard_normal(), -1, 1)), speed, nearest


def _speed_control(steer: float, speed: float, target: float) -> np.ndarray:
    gas = float(np.clip((target - speed) / target, 0.0, 1.0)) * 0.8
    brake = 0.6 if speed > 1.25 * target else 0.0
    return np.array([steer, gas, brake])


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)
