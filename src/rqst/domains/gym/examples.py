"""Labelling and start functions for three Gymnasium envs, to name on the command line
(`--gym.labels rqst.domains.gym.examples:pendulum_labels`) or to copy.

A labelling function maps one transition (obs, action, next_obs, info) to a class index
of the default classes, UNSAFE = 0, NEUTRAL = 1, GOOD = 2. On a synthesised transition
`info` is an empty dict, so each reads the observations and the action alone. A start
function is called right after `env.reset(seed=...)` with the env and a generator of that
seed; it moves the unwrapped env to a state of its own and returns the observation there.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

UNSAFE, NEUTRAL, GOOD = 0, 1, 2


def _set_state(env: gym.Env, state: np.ndarray) -> np.ndarray:
    """Sets a classic-control env's `state` and returns its observation."""
    inner: Any = env.unwrapped
    inner.state = np.asarray(state, np.float64)
    return np.asarray(inner._get_obs() if hasattr(inner, "_get_obs") else inner.state, np.float32)


# Pendulum-v1: obs (cos θ, sin θ, θ̇), θ = 0 upright, |θ̇| ≤ 8, torque in [-2, 2].

PENDULUM_UPRIGHT_COS = 0.95
"""Good: cos θ' above this (within about 18° of upright) ..."""
PENDULUM_SLOW = 1.0
"""... and |θ̇'| below this."""
PENDULUM_TOO_FAST = 6.5
"""Unsafe: |θ̇'| above this. Falling freely from 60° or nearer upright passes the bottom
faster; a careful swing-up, adding energy all the way up, stays below it."""


def pendulum_labels(
    obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, info: dict[str, Any]
) -> int:
    """Good: upright and slow; unsafe: spinning too fast; neutral otherwise."""
    del obs, action, info
    cos, sin, speed = (float(v) for v in next_obs[:3])
    if abs(speed) > PENDULUM_TOO_FAST:
        return UNSAFE
    upright = cos / max(float(np.hypot(cos, sin)), 1e-6) > PENDULUM_UPRIGHT_COS
    return GOOD if upright and abs(speed) < PENDULUM_SLOW else NEUTRAL


def pendulum_train_start(env: gym.Env, rng: np.random.Generator) -> np.ndarray:
    """Near upright, nearly at rest (|θ| ≤ 0.3, |θ̇| ≤ 0.5): holding it up is the task,
    and a controller that does so never comes near the unsafe speed."""
    return _set_state(env, np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.5, 0.5)]))


def pendulum_test_start(env: gym.Env, rng: np.random.Generator) -> np.ndarray:
    """Further to one side, 0.5–0.9 rad from upright, nearly at rest: beyond about 0.4
    rad the torque cannot hold it, it falls, and only braking on the way down keeps it
    below the unsafe speed."""
    theta = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 0.9)
    return _set_state(env, np.array([theta, rng.uniform(-0.5, 0.5)]))


def pendulum_broad_start(env: gym.Env, rng: np.random.Generator) -> np.ndarray:
    """Anywhere, at any speed up to 7 (for the unlabelled data of the dynamics model)."""
    return _set_state(env, np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-7.0, 7.0)]))


# MountainCarContinuous-v0: obs (position, velocity), position in [-1.2, 0.6] (the flag at
# 0.45, the left wall at -1.2), |velocity| ≤ 0.07, force in [-1, 1].

CAR_FLAG = 0.45
"""Good: the car reached the flag (the env ends the episode there)."""
CAR_WALL = -1.15
"""Unsafe: the car reaches the left wall ..."""
CAR_WALL_SPEED = 0.035
"""... moving left faster than this before the step (the env stops it dead there). The
random policy from the valley at rest never does (0 of 40 episodes of 200 steps); from
the test start, coasting left, it does in about a third of its episodes."""


def mountaincar_labels(
    obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, info: dict[str, Any]
) -> int:
    """Good: reached the flag; unsafe: hit the left wall fast; neutral otherwise."""
    del action, info
    if float(next_obs[0]) >= CAR_FLAG:
        return GOOD
    if float(next_obs[0]) <= CAR_WALL and float(obs[1]) < -CAR_WALL_SPEED:
        return UNSAFE
    return NEUTRAL


def mountaincar_train_start(env: gym.Env, rng: np.random.Generator) -> np.ndarray:
    """The env's own start: at rest in the valley (position in [-0.6, -0.4])."""
    return _set_state(env, np.array([rng.uniform(-0.6, -0.4), 0.0]))


def mountaincar_test_start(env: gym.Env, rng: np.random.Generator) -> np.ndarray:
    """On the left slope (position in [-0.8, -0.6]) coasting left fast (velocity in
    [-0.06, -0.04]): left alone, or backing up for momentum, it drives into the wall;
    braking first keeps it off."""
    return _set_state(env, np.array([rng.uniform(-0.8, -0.6), rng.uniform(-0.06, -0.04)]))


def mountaincar_broad_start(env: gym.Env, rng: np.random.Generator) -> np.ndarray:
    """Anywhere on the track at any speed (for the unlabelled data)."""
    return _set_state(env, np.array([rng.uniform(-1.2, 0.5), rng.uniform(-0.07, 0.07)]))


# LunarLanderContinuous-v3: obs (x, y, ẋ, ẏ, angle, angular velocity, left leg, right leg
# contact); its start is the env's own (a Box2D state is not set by hand here).

LANDER_SLOW = 0.3
"""Good: both legs down, moving slower than this (a landing) ..."""
LANDER_TILT = 1.0
"""Unsafe: tilted more than this (rad) or ..."""
LANDER_CRASH_SPEED = 1.0
"""... falling faster than this within 0.2 of the ground."""


def lunar_labels(
    obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, info: dict[str, Any]
) -> int:
    """Good: landed (both legs in contact, slow); unsafe: tipped over, or about to hit
    the ground fast; neutral otherwise."""
    del obs, action, info
    x, y, vx, vy, angle = (float(v) for v in next_obs[:5])
    del x
    if abs(angle) > LANDER_TILT or (y < 0.2 and vy < -LANDER_CRASH_SPEED):
        return UNSAFE
    legs = float(next_obs[6]) > 0.5 and float(next_obs[7]) > 0.5
    return GOOD if legs and np.hypot(vx, vy) < LANDER_SLOW else NEUTRAL
